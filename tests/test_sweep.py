"""Sweeps (serial, local Dask, a real scheduler on loopback) and calibration fits."""

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from peelnet.sweeps import make_cases

SCENE_TEXT = """
[params]
p_in = "30 kPa"
[[inlet]]
name = "in"
pressure = "{p_in}"
[[outlet]]
name = "out"
[[channel]]
name = "c1"
from = "in"
to = "out"
length = "20 mm"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
[run]
t_end = "0.05 s"
cells = 16
"""


@pytest.fixture
def SINGLE(tmp_path):
    path = tmp_path / "through.toml"
    path.write_text(SCENE_TEXT)
    return path


def test_grid_and_random_cases():
    grid = make_cases({"a": [1, 2], "b": ["1 mm", "2 mm", "3 mm"]})
    assert len(grid) == 6 and grid[0] == {"a": 1, "b": "1 mm"}
    rnd = make_cases({"x": "uniform:0.95 mm:1.05 mm", "y": [7]}, samples=50, seed=3)
    vals = [float(c["x"].split()[0]) for c in rnd]
    assert len(rnd) == 50 and all(0.95 <= v <= 1.05 for v in vals)
    assert all(c["x"].endswith(" mm") and c["y"] == 7 for c in rnd)
    assert make_cases({"x": "normal:1:0.1"}, samples=4, seed=1) == \
        make_cases({"x": "normal:1:0.1"}, samples=4, seed=1)
    with pytest.raises(ValueError, match="need samples"):
        make_cases({"x": "uniform:0:1"})


def test_serial_sweep_table_failures_and_rerun(tmp_path, SINGLE):
    params = {"params.p_in": ["20 kPa", "30 kPa", "-1 mm"]}   # the last one is invalid
    res = pn.sweep(SINGLE, params, mode="steady", out=tmp_path / "s", workers=0)
    assert len(res) == 3 and len(res.failed) == 1
    bad = res.failed[0]
    assert bad["params.p_in"] == "-1 mm" and "SceneError" in bad["error"]
    q = res.column("q_" + pn.load_scene(SINGLE).network.channels[0])
    assert q[1] > q[0] > 0 and math.isnan(q[2])
    # thin-gap scaling q ~ p^4 at small gaps (full law: a little less)
    assert 3.0 < math.log(q[1] / q[0]) / math.log(1.5) < 4.01
    text = (tmp_path / "s" / "sweep.csv").read_text().splitlines()
    assert len(text) == 4 and "status" in text[0]
    again = pn.sweep(SINGLE, params, mode="steady", out=tmp_path / "s", workers=0)
    assert again.skipped == 2 and len(again.failed) == 1
    np.testing.assert_array_equal(again.column("q_" + pn.load_scene(SINGLE).network.channels[0])[:2],
                                  q[:2])


def _dask_available():
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return shutil.which("dask") is not None


@pytest.mark.skipif(not _dask_available(), reason="dask.distributed not installed")
def test_sweep_on_a_real_scheduler_matches_serial(tmp_path, SINGLE):
    """A dask scheduler and one worker started as processes on loopback; the sweep through
    its address returns exactly the serial numbers."""
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(300):
            if sched_file.exists() and sched_file.stat().st_size > 0:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen(["dask", "worker", "--scheduler-file", str(sched_file),
                                       "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        params = {"params.p_in": ["20 kPa", "30 kPa"]}
        kw = dict(t_end=0.01)
        dist = pn.sweep(SINGLE, params, scheduler=address, **kw)
        serial = pn.sweep(SINGLE, params, workers=0, **kw)
        assert not dist.failed and not serial.failed
        ch = "q_" + pn.load_scene(SINGLE).network.channels[0]
        np.testing.assert_array_equal(dist.column(ch), serial.column(ch))
        np.testing.assert_array_equal(dist.column("steps"), serial.column("steps"))
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_cli_sweep_writes_the_table(tmp_path, capsys, SINGLE):
    from peelnet.cli import main

    code = main(["sweep", str(SINGLE), "--param", "params.p_in=20e3,30e3", "--steady",
                 "--out", str(tmp_path / "a"), "--workers", "0"])
    assert code == 0
    rows = (tmp_path / "a" / "sweep.csv").read_text().splitlines()
    assert len(rows) == 3
    code = main(["sweep", str(SINGLE), "--param", "nope.key=1", "--steady",
                 "--out", str(tmp_path / "b"), "--workers", "0"])
    assert code == 1
    assert "failed" in capsys.readouterr().out


def test_fit_compliance_round_trip_with_noise():
    L, r, a, h0 = 20e-3, 0.25e-3, 2.11e-12, 2e-6
    A0 = math.pi * (2 * r * h0 + h0**2)
    p = np.linspace(0, 60e3, 13)
    rng = np.random.default_rng(7)
    V_true = L * (A0 + a * p)
    noise = 0.005 * V_true.max()
    V = V_true + noise * rng.standard_normal(p.size)
    fit = pn.fit_compliance(p, V, L, r)
    assert abs(fit.a - a) < 4 * fit.a_err and fit.a_err < 0.02 * a
    assert abs(fit.h0 - h0) < 4 * fit.h0_err
    # exact data: exact fit
    exact = pn.fit_compliance(p, V_true, "20 mm", "0.25 mm")
    assert exact.a == pytest.approx(a, rel=1e-9) and exact.h0 == pytest.approx(h0, rel=1e-6)
    with pytest.raises(ValueError, match="at least 3"):
        pn.fit_compliance([1.0, 2.0], [1.0, 2.0], L, r)
    with pytest.raises(ValueError, match="expected a pressure"):
        pn.fit_compliance(["1 mm"] * 3, [1, 2, 3], L, r)


def test_builder_sweep_and_cases_keyed_by_scene(tmp_path, SINGLE):
    """A builder returning a Scene runs with its run settings; a different scene in the
    same folder is not mistaken for finished cases."""
    def build(p_in):
        return pn.parse_scene(SCENE_TEXT.replace('"30 kPa"', f'"{p_in}"'))

    res = pn.sweep(build, {"p_in": ["20 kPa", "30 kPa"]}, mode="steady", out=tmp_path,
                   workers=0)
    assert not res.failed and res.skipped == 0
    direct = pn.sweep(SINGLE, {"params.p_in": ["20 kPa", "30 kPa"]}, mode="steady",
                      out=tmp_path, workers=0)
    assert direct.skipped == 0
    np.testing.assert_allclose(direct.column("q_c1"), res.column("q_c1"), rtol=1e-12)


def test_sweep_keeps_a_result_file_per_case_when_asked(tmp_path, SINGLE):
    res = pn.sweep(SINGLE, {"params.p_in": ["20 kPa", "30 kPa"]}, t_end=0.005, out=tmp_path,
                   h5=True, workers=0)
    assert not res.failed
    files = sorted((tmp_path / "cases").glob("*.h5"))
    assert len(files) == 2
    for r in res.rows:
        back = pn.load(tmp_path / "cases" / f"{r['id']}.h5")
        assert back.status == "complete"
        assert back.flow("c1", "end")[-1] == pytest.approx(r["q_c1"], rel=1e-12)
