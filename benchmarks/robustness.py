"""Issue 12's day-one cases, measured: the README valve slam, a valve slammed to 10x its
closing pressure and released, a two-stage ladder from dry, a syringe pump into a sealed
channel (similarity exponents), a callable with a jump against the equivalent Step.

    python benchmarks/robustness.py        # writes results/robustness.{json,png}

Step counts and errors are deterministic; run times are single runs (noisy)."""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import peelnet as pn  # noqa: E402
from _common import RESULTS, footer, write  # noqa: E402
from test_robustness import CH, one_channel, two_stage_ladder, valve_line  # noqa: E402


def readme_valve():
    net = pn.Network(viscosity="1 mPa*s")
    net.add_inlet("in", pressure=pn.Step(0.0, "30 kPa"))
    net.add_inlet("pump", flow="0.5 uL/s")
    net.add_outlet("out")
    net.add_junction("j")
    net.add_channel("c1", "in", "j", length="20 mm", radius="0.25 mm", compliance="2.11 mm^2/MPa")
    net.add_channel("c2", "pump", "j", length="10 mm", radius="0.25 mm", compliance="2.11 mm^2/MPa")
    net.add_manifold("m1", "j", "out", length="10 mm", radius="1 mm")
    net.add_inlet("ctl", pressure=pn.Step(0.05, "200 kPa"))
    net.add_valve("v1", channel="c1", span=(0.45, 0.55), control="ctl", coupling=0.3)
    res = pn.simulate(net, 0.2)
    return {"steps": res.stats["steps"], "rejected": res.stats["rejected"],
            "run_time_s": res.stats["run_time"], "closure_end": float(res.closure("v1")[-1]),
            "mass_balance": res.mass_balance_error()}


def slam_release():
    ctl = pn.Piecewise([0.0, 0.5, 1.0], [0.0, 1e6, 0.0], interpolation="previous")
    res = pn.simulate(valve_line(ctl), 2.0, cells=32, initial="steady",
                      save_at=np.linspace(0, 2, 201))
    q_open = pn.steady(valve_line(0.0), cells=32).flow("c1")
    down = res.z("c1") > 0.55 * 20e-3
    v_down = (res.area("c1") * res.widths("c1"))[:, down].sum(axis=1)
    q_valve = res.flow("c1", "end") + np.gradient(v_down, res.t)
    shut = (res.t > 0.7) & (res.t < 1.0)
    return {"steps": res.stats["steps"], "rejected": res.stats["rejected"],
            "shut_valve_flow_over_open": float(np.abs(q_valve[shut]).max() / q_open),
            "recovery_rel_error": float(abs(res.flow("c1", "end")[-1] / q_open - 1)),
            "mass_balance": res.mass_balance_error()}, (res.t, q_valve / q_open,
                                                        res.flow("c1", "end") / q_open)


def ladder():
    res = pn.simulate(two_stage_ladder(), 1.0, cells=16, save_at=[0.05, 0.5])
    return {"steps": res.stats["steps"], "mass_balance": res.mass_balance_error()}


def syringe():
    net = pn.Network()
    net.add_inlet("pump", flow="0.5 uL/s")
    net.add_junction("end")
    net.add_channel("c", "pump", "end", length=50e-3, law="thin", contact_gap=1e-13, **CH)
    res = pn.simulate(net, 1.0, cells=128, save_at=np.geomspace(1e-3, 1.0, 61), rtol=1e-6)
    f = res.front("c")
    sel = (f > 0.05 * 50e-3) & (f < 0.4 * 50e-3) & (res.t > 0)
    lt = np.log(res.t[sel])
    return {"pressure_exponent": float(np.polyfit(lt, np.log(res.node_pressure("pump")[sel]), 1)[0]),
            "front_exponent": float(np.polyfit(lt, np.log(f[sel]), 1)[0]),
            "theory": [0.2, 0.8], "mass_balance": res.mass_balance_error()}


def jumps():
    out = {}
    for initial in ("dry", "steady"):
        a = pn.simulate(one_channel(lambda t: 30e3 if t > 0.01 else 0.0), 0.2, cells=64,
                        initial=initial)
        b = pn.simulate(one_channel(pn.Step(0.01, 30e3)), 0.2, cells=64, initial=initial)
        out[initial] = {"lambda_steps": a.stats["steps"], "step_steps": b.stats["steps"],
                        "ratio": a.stats["steps"] / b.stats["steps"]}
    return out


def main():
    slam, curves = slam_release()
    payload = {"readme_valve": readme_valve(), "slam_release": slam, "ladder": ladder(),
               "syringe": syringe(), "callable_jump": jumps()}
    write("robustness", payload)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    t, qv, qo = curves
    ax.plot(t, qv, label="through the valve")
    ax.plot(t, qo, "--", label="at the outlet")
    ax.axvspan(0.5, 1.0, color="0.9", label="control at 1 MPa")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("flow / open steady flow")
    ax.legend()
    ax.set_title("valve slammed to 10x its closing pressure and released", fontsize=9)
    fig.text(0.01, 0.01, footer(), fontsize=5)
    fig.tight_layout()
    fig.savefig(RESULTS / "robustness.png", dpi=120)
    for k, v in payload.items():
        print(k, v)


if __name__ == "__main__":
    main()
