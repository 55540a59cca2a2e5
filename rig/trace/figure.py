"""One basic cycle of a recording as a PNG: the CPUs, the nodes and the bus, windows shaded.

The cycle is the one that holds the worst lost slot (the one served latest; without a lost slot,
the first whole cycle recorded); its length is the schedule's basic cycle as the REF marks show
it (:meth:`rig.trace.timeline.Timeline.cycle_s`). Lanes, top to bottom:

- one per CPU: who held it, a colour per process (the rig's processes by name, the rest by
  comm; idle is white); a host probe's stall is hatched;
- one per node: its steps (grey, lower half), its sent slots from Tx trigger to send (green,
  upper half), its lost slots (red cross at the trigger), its late steps (orange triangle);
- the bus: every Tx enable window of the cycle (green: sent, red: lost), named; the REF
  (the cycle's start) as a dashed line.

Every Tx enable window is shaded across all lanes (the lost ones in red), so a reader sees at
once what held the CPUs while a slot had to go out.
"""

from __future__ import annotations

from pathlib import Path

from rig.trace.explain import Explanation
from rig.trace.timeline import Timeline

_DEFAULT_CYCLE_S = 0.010


def cycle_window(tl: Timeline, ex: Explanation | None) -> tuple[float, float]:
    """[start, end] of the cycle to draw (see the module docstring)."""
    length = tl.cycle_s() or _DEFAULT_CYCLE_S
    refs = tl.ref_starts()
    worst = ex.worst() if ex is not None else None
    if worst is not None:
        before = [r for r in refs if r <= worst.start]
        start = before[-1] if before and worst.start - before[-1] < length else worst.start - length / 3
    else:
        after = [r for r in refs if r >= tl.t0]
        start = after[0] if after else tl.t0
    return start, start + length


def _colours(names: list[str]) -> dict[str, tuple]:
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    return {n: cmap(i % 20) for i, n in enumerate(sorted(names))}


def draw_cycle(tl: Timeline, ex: Explanation | None, path: str | Path) -> Path:
    """Draw the cycle (see the module docstring) into ``path`` (PNG); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    a, b = cycle_window(tl, ex)
    ms = lambda t: (t - a) * 1e3  # noqa: E731 - the one conversion of the figure
    cpus = list(tl.rec.cpus)
    nodes = sorted(tl.nodes)
    lanes = [f"cpu{c}" for c in cpus] + nodes + ["bus"]
    y = {name: len(lanes) - 1 - i for i, name in enumerate(lanes)}
    fig, ax = plt.subplots(figsize=(14, 1.2 + 0.45 * len(lanes)))
    held = sorted({tl.name_of(s.pid, s.comm) for c in cpus for s in tl.slices_in(c, a, b) if s.pid != 0})
    colour = _colours(held)
    for c in cpus:
        for s in tl.slices_in(c, a, b):
            if s.pid == 0:
                continue
            x0, x1 = ms(max(a, s.start)), ms(min(b, s.end))
            ax.broken_barh([(x0, x1 - x0)], (y[f"cpu{c}"] - 0.4, 0.8), facecolors=colour[tl.name_of(s.pid, s.comm)])
        for st in tl.stalls.get(c, ()):
            if st.end > a and st.start < b and st.host:
                ax.broken_barh([(ms(st.start), (st.end - st.start) * 1e3)], (y[f"cpu{c}"] - 0.4, 0.8),
                               facecolors="none", edgecolors="red", hatch="///")
    for n in nodes:
        _node_lane(ax, tl, n, y[n], a, b, ms)
    _bus_lane(ax, tl, y["bus"], a, b, ms)
    for r in tl.ref_starts():
        if a <= r <= b:
            ax.axvline(ms(r), color="black", ls="--", lw=0.8)
            ax.text(ms(r), y["bus"] - 0.55, " REF", fontsize=7, va="top")
    ax.set_yticks([y[n] for n in lanes], lanes)
    ax.set_xlim(0, (b - a) * 1e3)
    ax.set_ylim(-0.6, len(lanes) - 0.4)
    ax.set_xlabel(f"ms after t = {a - tl.t0:.6f} s (one basic cycle, {(b - a) * 1e3:.1f} ms)")
    worst = ex.worst() if ex is not None else None
    title = f"rig trace {tl.rec.rig}"
    if worst is not None:
        title += (f": worst lost slot {worst.node} {worst.window} cc {worst.cycle}, {worst.late_us} us late"
                  f" -> {worst.cause}: {worst.culprit}")
    ax.set_title(title)
    handles = [Patch(facecolor=colour[n], label=n) for n in held]
    handles += [Patch(facecolor="green", alpha=0.15, label="Tx enable (sent)"),
                Patch(facecolor="red", alpha=0.2, label="Tx enable (lost)")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _node_lane(ax, tl: Timeline, n: str, yy: float, a: float, b: float, ms) -> None:
    tr = tl.nodes[n]
    steps = [(ms(s.start), max(0.02, (s.end - s.start) * 1e3)) for s in tr.steps if s.end > a and s.start < b]
    if steps:
        ax.broken_barh(steps, (yy - 0.4, 0.38), facecolors="0.55")
    for s in tr.slots:
        if s.go is not None and s.planned + s.enable_s > a and s.planned < b:
            ax.broken_barh([(ms(s.planned), max(0.02, (s.go - s.planned) * 1e3))], (yy + 0.02, 0.38),
                           facecolors="green")
            ax.axvspan(ms(s.planned), ms(s.planned + s.enable_s), color="green", alpha=0.06, lw=0)
    for s in tr.lost:
        if s.planned + s.enable_s > a and s.planned < b:
            ax.plot([ms(s.planned)], [yy + 0.2], marker="x", color="red", ms=9, mew=2)
            ax.axvspan(ms(s.planned), ms(s.planned + s.enable_s), color="red", alpha=0.15, lw=0)
    late = [ms(ls.start) for ls in tr.late_steps if a <= ls.start < b]
    if late:
        ax.plot(late, [yy - 0.2] * len(late), "v", color="orange", ms=7, ls="none")


def _bus_lane(ax, tl: Timeline, yy: float, a: float, b: float, ms) -> None:
    for tr in tl.nodes.values():
        for s, sent in [(s, True) for s in tr.slots] + [(s, False) for s in tr.lost]:
            if s.planned + s.enable_s <= a or s.planned >= b:
                continue
            x0 = ms(s.planned)
            ax.broken_barh([(x0, s.enable_s * 1e3)], (yy - 0.4, 0.8), facecolors="green" if sent else "red",
                           alpha=0.35 if sent else 0.6)
            ax.text(x0, yy + 0.45, s.win, fontsize=6, rotation=30, va="bottom")


__all__ = ["cycle_window", "draw_cycle"]
