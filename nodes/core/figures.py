"""PNG figures laid out like the paper's figures 4-11 (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

from nodes.core.sim import FIG4_PROFILE, STEP_T_S, SimResult

COLORS = ("black", "tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple")

LABELS = {"nh": r"$\Delta n_h$", "pi_t": r"$\Delta \pi_t$", "wf": r"$\Delta W_f$", "a8": r"$\Delta A_8$",
          "a125": r"$\Delta A_{125}$"}

TITLES = {
    "fig4": "Figure 4. Actuator effectiveness reconstruction result of the observer",
    "fig5": "Figure 5. FTC result of SMC design - controlled variables",
    "fig6": "Figure 6. FTC result of SMC design - control variables",
    "fig7": "Figure 7. Expected nozzle throat area A8 in SMC design",
    "fig8": "Figure 8. FTC result of ASMC design - controlled variables",
    "fig9": "Figure 9. FTC result of ASMC design - control variables",
    "fig10": "Figure 10. FTC result in different fault reconstruction (FC) situations",
    "fig11": "Figure 11. Switching function in different FC situations",
}


def _label(res: SimResult, tr) -> str:
    i = res.inputs.index("a8") if "a8" in res.inputs else 1
    if res.figure in ("fig10", "fig11"):
        acc = " (accurate)" if abs(tr.fhat[i] - tr.f[i]) < 1e-12 else ""
        return f"FC: $\\hat f_{{A8}}$ = {tr.fhat[i]:g}{acc}"
    return f"loss {100 * (1 - tr.f[i]):.0f} %"


def _t(tr):
    return tr.t - STEP_T_S


def _cases(ax, res: SimResult, series: str, j: int) -> None:
    """One line per case of ``res``: column ``j`` of its trace's ``series`` (``x``, ``u_app``,
    ``u_cmd``, ``s``) against the time after the command."""
    for c, tr in enumerate(res.cases):
        ax.plot(_t(tr), getattr(tr, series)[:, j], color=COLORS[c % len(COLORS)], lw=1.2, label=_label(res, tr))


def _fig4(plt, res: SimResult) -> list:
    """Figure 4: the real and the reconstructed effectiveness of A8 over the whole profile."""
    fig, ax = plt.subplots(figsize=(7, 4))
    full = res.full  # type: ignore[attr-defined]
    ax.plot(full["t"], full["f"], color="black", lw=1.5, label="real $f_{A8}$")
    ax.plot(full["t"], full["fhat"], color="tab:red", ls="--", lw=1.5, label="reconstructed $\\hat f_{A8}$")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("$f_{A8}$")
    ax.set_ylim(-0.1, 1.15)
    ax.set_xlim(0, full["t"][-1])
    for ts, _ in FIG4_PROFILE[1:]:
        ax.axvline(ts, color="0.85", lw=0.8, zorder=0)
    ax.legend(loc="lower left")
    ax.set_title(f"RMS error {res.reconstruction_rms:.2e} (scored from 0.3 s after each step)", fontsize=9)
    ax.grid(alpha=0.3)
    return [ax]


def _outputs(plt, res: SimResult):
    """Figures 5 and 8: the controlled variables, one panel each."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for j, (ax, name) in enumerate(zip(axes, res.outputs)):
        _cases(ax, res, "x", j)
        ax.set_title(f"({'ab'[j]}) {LABELS.get(name, name)}")
    return axes


def _inputs(plt, res: SimResult):
    """Figures 6 and 9: the control variables (actuator outputs), one panel each."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for j, (ax, name) in enumerate(zip(axes, res.inputs)):
        _cases(ax, res, "u_app", j)
        ax.set_title(f"({'abc'[j]}) {LABELS.get(name, name)} (actuator output)")
    return axes


def _fig7(plt, res: SimResult) -> list:
    """Figure 7: the commanded (expected) nozzle throat area A8."""
    fig, ax = plt.subplots(figsize=(7, 4))
    j = res.inputs.index("a8") if "a8" in res.inputs else 1
    _cases(ax, res, "u_cmd", j)
    ax.set_title(f"expected (commanded) {LABELS['a8']}")
    return [ax]


def _fig10(plt, res: SimResult) -> list:
    """Figure 10: the controlled variables (left column) and the control variables (right)."""
    fig = plt.figure(figsize=(12, 7))
    gs = fig.add_gridspec(6, 2)
    axes = []
    for j, name in enumerate(res.outputs):
        ax = fig.add_subplot(gs[3 * j : 3 * j + 3, 0])
        _cases(ax, res, "x", j)
        ax.set_ylabel(LABELS.get(name, name))
        axes.append(ax)
    axes[0].set_title("(a) controlled variables")
    for j, name in enumerate(res.inputs):
        ax = fig.add_subplot(gs[2 * j : 2 * j + 2, 1])
        _cases(ax, res, "u_app", j)
        ax.set_ylabel(LABELS.get(name, name))
        axes.append(ax)
    axes[2].set_title("(b) control variables (actuator output)")
    return axes


def _fig11(plt, res: SimResult):
    """Figure 11: the switching functions, one panel each."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for j, ax in enumerate(axes):
        _cases(ax, res, "s", j)
        ax.set_title(f"({'ab'[j]}) switching function $s_{j + 1}$")
    return axes


#: The drawer of each figure: ``drawer(pyplot, res)`` -> its axes (of one new figure).
_DRAWERS = {"fig4": _fig4, "fig5": _outputs, "fig6": _inputs, "fig7": _fig7, "fig8": _outputs,
            "fig9": _inputs, "fig10": _fig10, "fig11": _fig11}


def plot(res: SimResult, path: str | Path) -> Path:
    """Draw ``res`` like the paper's figure and save it as a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig_id = res.figure
    draw = _DRAWERS.get(fig_id)
    if draw is None:  # pragma: no cover - simulate() refuses other names
        raise ValueError(fig_id)
    axes = draw(plt, res)
    fig = axes[0].figure
    if fig_id != "fig4":
        for ax in axes:
            ax.grid(alpha=0.3)
            ax.set_xlabel("time after the command (s)")
            ax.axvline(0.0, color="0.8", lw=0.8, zorder=0)
        axes[0].legend(fontsize=8)
    law = {"smc": "SMC", "asmc": "ASMC", "observer": "SMO"}.get(res.law, res.law)
    sub = f" [{law}, allocation {res.allocation}, normalised units]" if res.allocation else " [normalised units]"
    fig.suptitle(TITLES[fig_id] + sub, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
