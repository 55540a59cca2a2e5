"""Fault campaigns: a grid of lockstep runs of one scenario, in parallel, with a verdict per cell.

``rig campaign SPEC.toml [-o DIR] [--workers N] [--scheduler ADDRESS] [--resume] [--json FILE]
[--junit FILE]`` (:mod:`rig.cli.campaign`). A campaign file::

    [campaign]
    name = "a8-loe-onset"
    base = "../scenarios/a8-loe-sweep.toml"   # any scenario file, relative to this one
    description = "..."
    duration_s = 0.0                          # 0: the base's; else every cell's duration
    config = ""                               # rig.toml (default: --config, $RIG_CONFIG, config/rig.toml)

    [[axes]]                                  # named axes: a list or a range over one key
    name = "f"
    key = "actions.0.fault.value"             # actions.N.FIELD[.SUB] of the cell's scenario
    range = { start = 0.0, stop = 1.0, step = 0.05 }

    [[axes]]
    name = "law"
    key = "config.controller.law"             # config.SECTION.KEY: a rig.toml key, for the cell only
    values = ["smc", "asmc", "ca"]            # (scale = true: the value multiplies the base's)
                                              # or scenario.seed / scenario.duration_s

    [[actions]]   # actions added to the base's (their indices follow the base's own)
    [[checks]]    # checks added to the base's (the scenario check kinds)
    [[metrics]]   # figures of each cell, with an optional limit `max` that the verdict obeys
    name = "iae_pi_t"
    kind = "iae"                              # iae | settling_time | peak | time_at_limit
    signal = "pi_t"
    reference = "pi_t_sp"

    [[cells]]     # optional: listed cells over some axes, times the product of the others
    f = 0.5

A table value on a key (``key = "actions.1.fault"``, ``values = [{ name = "lock", target = "a8" }]``)
replaces that whole table. A base scenario's ``sweep`` is dropped: the axes take its place.
Every cell is a complete scenario, checked like a scenario file (and its fault requests against
the catalogue, its rig overrides against the configuration) before anything runs: a bad key,
an empty axis or a value of the wrong type is one ``error:`` line naming the file and the key.

Every cell is one lockstep run (:class:`rig.scenario.LockstepDriver`) whose seed is the cell's
scenario seed (the base's, or a ``scenario.seed`` axis): never the worker's, so a cell's result
is the same, to the bit, on any worker and in any order. The rooms: :mod:`~rig.campaign.spec`
(the file and its cells), :mod:`~rig.campaign.cell` (one cell's run, in a worker),
:mod:`~rig.campaign.metrics`, :mod:`~rig.campaign.executor` (a process pool, or a Dask
cluster), :mod:`~rig.campaign.results` (the results directory), :mod:`~rig.campaign.runner`
(running them, the progress line), :mod:`~rig.campaign.report` (heatmaps, JUnit, JSON).
"""

from __future__ import annotations

from rig.campaign.cell import CellResult, CellTask, run_cell
from rig.campaign.executor import DaskExecutor, PoolExecutor
from rig.campaign.results import ResultsDir
from rig.campaign.runner import Summary, run, task_of
from rig.campaign.spec import Axis, Campaign, Cell, Metric, expand, load_campaign, select

__all__ = ["Axis", "Campaign", "Cell", "CellResult", "CellTask", "DaskExecutor", "Metric", "PoolExecutor",
           "ResultsDir", "Summary", "expand", "load_campaign", "run", "run_cell", "select", "task_of"]
