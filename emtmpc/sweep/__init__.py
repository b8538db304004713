"""Parameter sweeps: many :class:`~emtmpc.sim.spec.RunSpec` runs on a local pool or a Dask
cluster, resumable, with a results table and the Pareto view of AHP weight sweeps.

* :mod:`emtmpc.sweep.spec` — the sweep spec (TOML), its validation and expansion, run keys;
* :mod:`emtmpc.sweep.runner` — executors (local process pool, Dask) and the resumable driver;
* :mod:`emtmpc.sweep.table` — one record file per finished run, the table (Parquet or CSV);
* :mod:`emtmpc.sweep.pareto` — corrected fuel against the reserves, non-dominated runs, plot.

See docs/sweep.md.
"""

from emtmpc.sweep.spec import Sweep, SweepRun, expand, load_sweep

__all__ = ["Sweep", "SweepRun", "expand", "load_sweep"]
