"""Time the compiled grid kernel (FastGrid) against EMTModel.evaluate; print median us as JSON.

    python benchmarks/bench_fast_model.py [--reps 3000] [--numpy-reps 300]

The workload is the MPC's: H = 20 horizon demands x D decisions (the 13 x 17 = 221 envelope grid
and the 19 x 21 = 399 command grid of configs/controllers/mpc.toml) at one SOC. The demands are
stages of a synthetic speed trace (accelerations, cruise, hard braking, stops) through
``Longitudinal.stage``; every call gets the next 20-stage window, so no two consecutive calls see
the same inputs. Each call is timed alone with ``perf_counter_ns`` with the garbage collector off.
One core: the kernel is single-threaded. The figures are only meaningful on an idle machine,
hence the load average in the output.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path
from typing import TYPE_CHECKING

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

if TYPE_CHECKING:     # numpy, numba and the package are imported where used, under the entry's handlers
    import numpy as np

    from emtmpc.model import EMTModel

TARGET_US = 150.0   # H=20 x D=221 on one core
H = 20


def _grid(model: EMTModel, n_speed: int, n_torque: int) -> tuple[np.ndarray, np.ndarray]:
    from emtmpc.model import decision_grid

    w_e, _, t_e = decision_grid(model, n_speed, n_torque)
    return w_e, t_e


def _demands(model: EMTModel, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-stage mean speed, force and electric load of a synthetic 1 s speed trace."""
    import numpy as np

    rng = np.random.default_rng(seed)
    v = [0.0]
    while len(v) < n + 1:
        target = float(rng.choice([0.0, rng.uniform(3.0, 20.0)]))
        rate = rng.uniform(0.5, 2.5) if target > v[-1] else -rng.uniform(1.0, 5.0)
        while (rate > 0 and v[-1] < target) or (rate < 0 and v[-1] > target):
            v.append(float(np.clip(v[-1] + rate, 0.0, 20.0)))
        v.extend([target] * int(rng.integers(0, 15)))
    v = np.asarray(v[:n + 1])
    f = rng.uniform(0.03, 0.12, n)
    vm, _, force, _ = model.longitudinal.stage(v[:-1], v[1:], 1.0, f)
    p_c = rng.uniform(0.0, 150e3, n)
    return vm, force, p_c


def _time(fn, windows, reps: int) -> np.ndarray:
    from emtmpc.timing import time_calls

    calls = [windows[k % len(windows)] for k in range(reps)]
    return time_calls(fn, calls, warmup=calls[:20])


def _stats(us: np.ndarray) -> dict[str, float]:
    import numpy as np

    return {"median_us": round(float(np.median(us)), 1), "p99_us": round(float(np.percentile(us, 99)), 1),
            "min_us": round(float(us.min()), 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3000, help="timed calls of the compiled kernel")
    ap.add_argument("--numpy-reps", type=int, default=300, help="timed calls of EMTModel.evaluate")
    args = ap.parse_args(argv)
    if args.reps < 100 or args.numpy_reps < 20:
        print("bench_fast_model: need --reps >= 100 and --numpy-reps >= 20", file=sys.stderr)
        return 2
    import numba
    import numpy as np

    from emtmpc.config import load_vehicle
    from emtmpc.model import EMTModel
    from emtmpc.model.fast import FastGrid, evaluate_grid, pack

    model = EMTModel.from_config(load_vehicle())
    vm, force, p_c = _demands(model, 600)
    soc = model.battery.soc0
    windows = [(vm[i:i + H].copy(), force[i:i + H].copy(), p_c[i:i + H].copy(), soc, 1.0)
               for i in range(0, vm.size - H, 7)]
    params, bits = pack(model)

    res: dict = {"benchmark": "EMT model on an H x D grid: FastGrid vs EMTModel.evaluate",
                 "target_us": TARGET_US, "target_grid": f"{H}x221"}
    for n_speed, n_torque in ((13, 17), (19, 21)):
        w_e, t_e = _grid(model, n_speed, n_torque)
        d = w_e.size
        fg = FastGrid(model, w_e, t_e)
        we2, te2 = w_e[None, :], t_e[None, :]

        def ref(v, f, pc, s, dt, we2=we2, te2=te2):
            return model.evaluate(v[:, None], f[:, None], pc[:, None], s, we2, te2, dt)

        def raw(v, f, pc, s, dt, w_e=w_e, t_e=t_e):
            return evaluate_grid(params, bits, v, f, pc, s, w_e, t_e, dt)

        fast = _stats(_time(fg, windows, args.reps))
        raw_s = _stats(_time(raw, windows, max(args.reps // 3, 100)))
        num = _stats(_time(ref, windows, args.numpy_reps))
        entry = {"H": H, "D": d, "points": H * d, "fastgrid": fast, "numpy_evaluate": num,
                 "evaluate_grid_from_python": raw_s,
                 "speedup_median": round(num["median_us"] / fast["median_us"], 1),
                 "fastgrid_ns_per_point": round(1e3 * fast["median_us"] / (H * d), 2)}
        if d == 221:
            entry["target_met"] = fast["median_us"] <= TARGET_US
        res[f"{H}x{d}"] = entry
    res.update({"python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__,
                "cpus": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2),
                "note": "fastgrid: decision columns precomputed once per grid; evaluate_grid_from_python: "
                        "the 9-tuple kernel incl. column work and boxing of nine arrays"})
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "bench_fast_model")
