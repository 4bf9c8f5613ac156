"""The command line: every shipped scene runs; bad input exits 2 with one message;
an interrupted run leaves a readable result file."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from peelnet.cli import main

ROOT = Path(__file__).resolve().parent.parent
NETWORKS = ROOT / "networks"
SCENES = sorted(NETWORKS.glob("*.toml"))


def short_time(path):
    from peelnet.scene import load_scene

    t_end = load_scene(path).run.get("t_end") or 0.05
    return min(t_end, 0.02)


@pytest.mark.parametrize("scene", SCENES, ids=lambda p: p.stem)
def test_every_shipped_scene_runs_and_writes_its_files(scene, tmp_path, capsys):
    from peelnet.scene import load_scene

    sc = load_scene(scene)
    t_end = short_time(scene)
    code = main(["run", str(scene), "--t-end", str(t_end), "--out", str(tmp_path)])
    out = capsys.readouterr()
    assert code == 0, out.err
    res = pn.load(tmp_path / "result.h5")
    assert res.status == "complete" and res.t[-1] == pytest.approx(t_end)
    assert res.mass_balance_error() < 1e-9
    if sc.output.get("plots", True):
        for f in ("fronts.png", "boundary_flows.png", "network.png", "profiles.png"):
            assert (tmp_path / f).stat().st_size > 1000, f
    if sc.output.get("gif", True):
        assert (tmp_path / "network.gif").stat().st_size > 1000
    for b in sc.network.beams:
        assert f"beam {b!r}: tip" in out.out
        assert (tmp_path / f"beam_{b}.png").stat().st_size > 1000
        np.testing.assert_array_equal(res.tip(b), res.deflection(b)[2][:, -1])
    assert "done (complete)" in out.out and "mass-balance error" in out.out


def test_info_and_steady(tmp_path, capsys):
    scene = str(NETWORKS / "array120.toml")
    assert main(["info", scene]) == 0
    out = capsys.readouterr().out
    assert "120 peeling channels" in out and "3840 cells" in out and "unknowns" in out
    assert main(["steady", scene, "--out", str(tmp_path), "--plot"]) == 0
    assert (tmp_path / "steady.json").exists() and (tmp_path / "steady_network.png").exists()


def test_csv_output(tmp_path):
    scene = str(NETWORKS / "single_channel.toml")
    assert main(["run", scene, "--t-end", "0.01", "--out", str(tmp_path), "--csv",
                 "--no-plot", "--quiet"]) == 0
    lines = (tmp_path / "series.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[0] == "t_s" and "p_in_Pa" in header and "front_c1_m" in header
    assert len(lines) == 102


BAD = {
    "syntax": ('name = "c1', "TOML syntax error"),
    "unknown key": ('lenght = "20 mm"', "unknown key (did you mean 'length'?)"),
    "missing key": ("", "missing required key 'length'"),
    "dimension": ('length = "20 kPa"', "expected a length (in m), got 20 kPa"),
    "range": ('length = "-2 mm"', "channel 'c1'.length: must be > 0, got -2 mm"),
}


def _scene_with(tmp_path, line):
    text = (NETWORKS / "single_channel.toml").read_text()
    text = text.replace('length = "20 mm"', line) if "name" not in line else \
        text.replace('name = "c1"', line)
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_scene_exits_2_with_one_message(case, tmp_path, capsys):
    line, expect = BAD[case]
    path = _scene_with(tmp_path, line)
    code = main(["run", str(path), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert expect in err and str(path) in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_bad_scene_structure_classes(tmp_path, capsys):
    base = (NETWORKS / "single_channel.toml").read_text()
    cases = {
        "unknown node": (base.replace('to = "end"', 'to = "ned"'),
                         "channel 'c1'.to: unknown node 'ned' (did you mean 'end'?)"),
        "duplicate": (base.replace('name = "end"', 'name = "in"'), "duplicate name 'in'"),
        "no pressure boundary": (base + '\n[[junction]]\nname="x"\n[[junction]]\nname="y"\n'
                                 '[[channel]]\nname="c2"\nfrom="x"\nto="y"\nlength=0.01\n'
                                 'radius=1e-4\ncompliance=1e-12\n', "no pressure boundary"),
        "valve on manifold": (base + '\n[[outlet]]\nname="o"\n[[manifold]]\nname="m"\n'
                              'from="end"\nto="o"\nlength=0.01\nradius=1e-3\n[[valve]]\n'
                              'name="v"\nchannel="m"\nspan=[0.4,0.6]\ncontrol="in"\n'
                              'coupling=0.3\n', "a valve needs a peeling channel"),
    }
    for name, (text, expect) in cases.items():
        # [run]/[output] tables must stay last in TOML: move appended elements before them
        head, sep, tail = text.partition("\n[run]")
        if "[[" in tail.split("[output]")[-1]:
            extra = tail[tail.index("[[", tail.index("[output]")):]
            tail = tail[:tail.index("[[", tail.index("[output]"))]
            text = head + "\n" + extra + sep + tail
        p = tmp_path / f"{name.replace(' ', '_')}.toml"
        p.write_text(text)
        code = main(["info", str(p)])
        err = capsys.readouterr().err
        assert code == 2, name
        assert expect in err, (name, err)
        assert "Traceback" not in err


def test_missing_file_exits_2(capsys):
    assert main(["info", "no/such/scene.toml"]) == 2
    assert "cannot read the scene file" in capsys.readouterr().err


def test_help_everywhere():
    for args in ([], ["run"], ["steady"], ["info"], ["plot"], ["sweep"]):
        r = subprocess.run([sys.executable, "-m", "peelnet", *args, "--help"],
                           capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 0 and "usage: peelnet" in r.stdout, args


def test_interrupted_run_leaves_a_readable_file(tmp_path):
    """SIGINT to a real `peelnet run`: exit 130, a valid HDF5 file whose saved times are a
    consistent, increasing prefix of the requested ones followed by the state reached at
    the moment of the stop (``stats["t_reached"]``)."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "peelnet", "run", str(NETWORKS / "array120.toml"),
           "--t-end", "20", "--set", "run.save.count=2001", "--set", "run.dt_max=1e-4",
           "--set", "run.event_saves=false",           # the saves: exactly the grid
           "--out", str(out), "--no-plot"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    h5 = out / "result.h5"
    deadline = time.time() + 300
    while time.time() < deadline and not (h5.exists() and h5.stat().st_size > 200_000):
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    time.sleep(1.0)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    res = pn.load(h5)
    assert res.status == "interrupted"
    n = res.t.size
    assert n >= 2 and np.all(np.diff(res.t) > 0)
    assert res.t[-1] == res.stats["t_reached"]
    grid = np.linspace(0, 20, 2001)
    m = n - 1 if res.t[-1] not in grid else n       # the reached state is extra
    np.testing.assert_allclose(res.t[:m], grid[:m], rtol=1e-12)
    assert m == n or grid[m - 1] < res.t[-1] < grid[m]
    for arr in (res.node_p, res.edge_q, res.bvol, res.vol, res.p_cells):
        assert arr.shape[0] == n
    assert res.mass_balance_error() < 1e-9
