"""Event-aware saving: extra saved states around events, without changing the run."""

import numpy as np
import pytest

import peelnet as pn
from peelnet.saving import EVENT_REFINE, EVENT_WINDOW, MAX_EXTRA, fine_times

from test_valves import CH as _CH, ring      # the valve tests' ring valve

CH = {k: v for k, v in _CH.items() if k != "length"}


@pytest.fixture(scope="module")
def pair():
    net = ring(pn.Piecewise([0.0, 0.2, 0.4], [0.0, 3e5, 0.0]))
    kw = dict(cells=24, initial="steady")
    return (pn.simulate(net, 0.6, event_saves=True, **kw),
            pn.simulate(net, 0.6, event_saves=False, **kw))


def test_fine_times():
    t = fine_times([0.0, 1.0, 3.0], refine=4)
    np.testing.assert_allclose(t, [0.25, 0.5, 0.75, 1.5, 2.0, 2.5])
    assert fine_times([0.0, 1.0], refine=1).size == 0


def test_extra_saves_sit_around_events_and_change_nothing_else(pair):
    ev, plain = pair
    assert plain.t.size == 101 and len(ev.events) >= 2
    assert ev.stats["steps"] == plain.stats["steps"]          # interpolation only
    common = np.isin(ev.t, plain.t)
    assert common.sum() == plain.t.size
    # the grid's states are the very same numbers
    np.testing.assert_array_equal(ev.node_p[common], plain.node_p)
    np.testing.assert_array_equal(ev.p_cells[common], plain.p_cells)
    np.testing.assert_array_equal(ev.closure("v")[common], plain.closure("v"))
    extra = ev.t[~common]
    dt = 0.6 / 100
    assert extra.size > 0 and np.all(np.diff(ev.t) > 0)
    # every extra save is within the window of an event, on the 10x finer grid
    dist = np.min(np.abs(extra[:, None] - ev.events.time[None, :]), axis=1)
    assert np.all(dist <= EVENT_WINDOW * dt * (1 + 1e-9))
    k = np.round(extra / (dt / EVENT_REFINE))
    np.testing.assert_allclose(extra, k * dt / EVENT_REFINE, rtol=1e-9)
    # and around each event the whole fine grid of the window is there: the saved
    # spacing drops tenfold
    for te in ev.events.time:
        near = ev.t[np.abs(ev.t - te) < EVENT_WINDOW * dt * 0.999]
        assert near.size >= 2 * EVENT_WINDOW * EVENT_REFINE - 2
        assert np.max(np.diff(near)) == pytest.approx(dt / EVENT_REFINE, rel=1e-6)
    assert ev.mass_balance_error() < 1e-9


def test_explicit_saves_are_kept_as_given():
    res = pn.simulate(ring(pn.Step(0.1, 3e5)), 0.3, cells=16, initial="steady",
                      save_at=np.linspace(0, 0.3, 31))
    assert len(res.events) >= 1
    np.testing.assert_allclose(res.t, np.linspace(0, 0.3, 31), rtol=1e-12)


def test_extra_saves_are_capped_and_written_to_the_file(tmp_path):
    """Sixty sealed channels whose fronts arrive within a few grid intervals (sixty
    events) keep at most MAX_EXTRA extra saves per grid save; the HDF5 file holds the
    same times."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    for k in range(60):
        net.add_junction(f"e{k}")
        net.add_channel(f"c{k}", "in", f"e{k}", length=1e-3 + 2e-3 * k / 59, **CH)
    res = pn.simulate(net, 5e-3, cells=8, out=tmp_path / "r.h5")
    assert len(res.events.where(kind="front_reached")) > 50
    assert 101 < res.t.size <= 101 * (1 + MAX_EXTRA)
    back = pn.load(tmp_path / "r.h5")
    np.testing.assert_array_equal(back.t, res.t)
    assert res.mass_balance_error() < 1e-9


def test_no_extra_saves_when_the_memory_limit_would_not_hold_them():
    from peelnet.discretise import memory_estimate

    net = ring(pn.Piecewise([0.0, 0.2, 0.4], [0.0, 3e5, 0.0]))
    lo = memory_estimate(net, 24, n_saved=101)["total"]
    hi = memory_estimate(net, 24, n_saved=101 * (1 + MAX_EXTRA))["total"]
    assert hi > lo
    res = pn.simulate(net, 0.6, cells=24, initial="steady", memory_limit=0.5 * (lo + hi))
    assert res.t.size == 101 and len(res.events) >= 2


def test_scene_count_grid_is_refined_unless_the_scene_says_not():
    from pathlib import Path

    path = Path(__file__).parent.parent / "networks" / "ring_valve.toml"
    sc = pn.load_scene(path)
    assert sc.run["save"]["count"] == 201
    res = pn.simulate(sc)
    assert len(res.events) >= 1 and res.t.size > 201
    assert np.all(np.isin(np.linspace(0, sc.run["t_end"], 201), res.t))
    off = pn.simulate(pn.load_scene(path, overrides={"run.event_saves": False}))
    assert off.t.size == 201
    assert pn.simulate(sc, event_saves=False).t.size == 201
    # an explicit list of times is refined only when asked
    times = list(np.linspace(0, 1.2, 13))
    kept = pn.simulate(sc.network, 1.2, cells=16, save_at=times)
    assert kept.t.size == 13 and len(kept.events) >= 1
    more = pn.simulate(sc.network, 1.2, cells=16, save_at=times, event_saves=True)
    assert more.t.size > 13


def _offline_kept(save, events, t_end):
    """The saved times the event saver's rule gives, decided on the whole run at once:
    the grid, plus the fine times within the window of an event, the earliest
    ``MAX_EXTRA`` per grid save."""
    fine = fine_times(save)
    window = EVENT_WINDOW * t_end / (save.size - 1)
    ev = np.asarray(events, float)
    near = np.min(np.abs(fine[:, None] - ev[None, :]), axis=1) <= window if ev.size else \
        np.zeros(fine.size, bool)
    extra = fine[near][:MAX_EXTRA * save.size]
    return np.union1d(save, extra)


@pytest.mark.parametrize("case", ["ring", "sixty fronts"])
@pytest.mark.parametrize("buffer_rows", [None, 7])
def test_kept_times_are_the_rule_decided_on_the_whole_run(case, buffer_rows, monkeypatch):
    """Batch by batch, with a batch's events delivered before its outputs, the saver
    keeps exactly what its rule keeps when decided on the whole run at once (the same
    times and the same numbers as a run saving the whole fine grid) -- also with an
    output buffer of 7 rows, i.e. a batch every few steps, so that events fall just
    after batch ends."""
    if buffer_rows is not None:
        import peelnet.stepper as S

        plain = S.make_out
        monkeypatch.setattr(S, "make_out", lambda times, n_p, n_cells, n_bnd: plain(
            times, n_p, n_cells, n_bnd, budget_floats=buffer_rows * (2 * n_p + n_bnd + 1)))
    if case == "ring":
        net, t_end, kw = ring(pn.Piecewise([0.0, 0.2, 0.4], [0.0, 3e5, 0.0])), 0.6, \
            dict(cells=24, initial="steady")
    else:
        net = pn.Network()
        net.add_inlet("in", pressure=30e3)
        for k in range(60):
            net.add_junction(f"e{k}")
            net.add_channel(f"c{k}", "in", f"e{k}", length=1e-3 + 2e-3 * k / 59, **CH)
        t_end, kw = 5e-3, dict(cells=8)
    ev = pn.simulate(net, t_end, event_saves=True, **kw)
    save = np.linspace(0.0, t_end, 101)
    every = pn.simulate(net, t_end, event_saves=False,
                        save_at=np.union1d(save, fine_times(save)), **kw)
    assert ev.stats["steps"] == every.stats["steps"]
    np.testing.assert_array_equal(ev.events.time, every.events.time)
    want = _offline_kept(save, every.events.time, t_end)
    assert want.size > save.size                       # the rule keeps extra times
    np.testing.assert_array_equal(ev.t, want)
    rows = np.isin(every.t, want)
    np.testing.assert_array_equal(ev.p_cells, every.p_cells[rows])
    np.testing.assert_array_equal(ev.node_p, every.node_p[rows])


# ---------------------------------------------------------------------------------------
# save_at="steps": the state of every accepted step
# ---------------------------------------------------------------------------------------
def _fill():
    net = pn.Network(viscosity=1e-3, contact_gap=1e-13)
    net.add_inlet("in", pressure=pn.Piecewise([0.0, 0.05], [3e4, 4.5e4]))   # a breakpoint
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, radius=0.25e-3, compliance=2.11e-12)
    return net


@pytest.mark.parametrize("buffer_rows", [None, 3])
def test_save_at_steps_keeps_every_step_as_the_solver_has_it(buffer_rows, monkeypatch):
    """One saved row per accepted step (and the start), in time order, ending at t_end;
    the very numbers a run asking for those times gets (the same steps: outputs are
    interpolated, never landed on, and at a step's own time the interpolant is its
    state) -- also when a 3-row buffer is drained every few steps."""
    if buffer_rows is not None:
        import peelnet.stepper as S

        plain = S.make_out
        monkeypatch.setattr(S, "make_out", lambda times, n_p, n_cells, n_bnd, steps=False:
                            plain(times, n_p, n_cells, n_bnd, steps=steps,
                                  budget_floats=buffer_rows * (2 * n_p + n_bnd + 1)))
    net = _fill()
    res = pn.simulate(net, 0.2, cells=16, save_at="steps")
    assert res.t.size == res.stats["steps"] + 1
    assert res.t[0] == 0.0 and res.t[-1] == 0.2 and np.all(np.diff(res.t) > 0)
    assert 0.05 in res.t                                # the breakpoint is a step
    assert len(res.events.where("front_reached", "end")) == 1
    assert res.mass_balance_error() < 1e-12
    asked = pn.simulate(net, 0.2, cells=16, save_at=res.t)
    assert asked.stats["steps"] == res.stats["steps"]
    np.testing.assert_array_equal(asked.t, res.t)
    np.testing.assert_array_equal(asked.p_cells, res.p_cells)
    np.testing.assert_array_equal(asked.node_p, res.node_p)
    np.testing.assert_array_equal(asked.flow("c", "start")[1:], res.flow("c", "start")[1:])


def test_save_at_steps_with_beams_keeps_the_beam_at_every_step():
    """With a beam, the beam is advanced through its sample times as in any run, and its
    deflection is saved at every step."""
    from test_beam import _actuator

    net, _ = _actuator(2e4)
    kw = dict(cells=8, beam_samples=20)
    res = pn.simulate(net, 0.05, save_at="steps", **kw)
    assert res.t.size == res.stats["steps"] + 1 and np.all(np.diff(res.t) > 0)
    tip = res.tip("beam")
    assert tip.shape[0] == res.t.size and np.all(np.isfinite(tip)) and np.any(tip != tip[0])
    asked = pn.simulate(net, 0.05, save_at=res.t, **kw)
    np.testing.assert_array_equal(asked.p_cells, res.p_cells)


def test_save_at_steps_stopped_early_and_bad_spellings():
    net = _fill()
    res = pn.simulate(net, 0.2, cells=16, save_at="steps", max_steps=37)
    assert res.status == "stopped" and res.t.size == res.stats["steps"] + 1
    assert res.stats["steps"] == 37                    # (64 before: a call's quota)
    with pytest.raises(ValueError, match="event_saves"):
        pn.simulate(net, 0.2, cells=16, save_at="steps", event_saves=True)
    with pytest.raises(ValueError, match="save_at: cannot read 'step'.*or 'steps'"):
        pn.simulate(net, 0.2, cells=16, save_at="step")
    # one time given as text is still one save time
    np.testing.assert_allclose(pn.simulate(net, 0.2, cells=16, save_at="100 ms").t,
                               [0.0, 0.1, 0.2], rtol=1e-12)


def test_scene_save_steps(tmp_path, capsys):
    from peelnet.cli import main
    from peelnet.scene import SceneError, load_scene

    text = '''
[network]
viscosity = "1 mPa s"
contact_gap = "0.1 pm"
[[inlet]]
name = "in"
pressure = "30 kPa"
[[junction]]
name = "end"
[[channel]]
name = "c"
from = "in"
to = "end"
length = "20 mm"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
[run]
t_end = "0.1 s"
cells = 16
save = "steps"
'''
    path = tmp_path / "s.toml"
    path.write_text(text)
    sc = load_scene(path)
    res = pn.simulate(sc)
    assert res.t.size == res.stats["steps"] + 1
    assert main(["info", str(path)]) == 0
    assert "every step saved" in capsys.readouterr().out
    sc.save(tmp_path / "again.toml")
    assert load_scene(tmp_path / "again.toml").run["save"] == "steps"
    path.write_text(text.replace('save = "steps"', 'save = "steps"\nevent_saves = true'))
    with pytest.raises(ValueError, match="event_saves"):
        pn.simulate(load_scene(path))
    path.write_text(text.replace('save = "steps"', 'save = "often"'))
    with pytest.raises(SceneError, match="run.save"):
        load_scene(path)
