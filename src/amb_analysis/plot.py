"""The usual figures of a recording (`amb plot FILE OUTDIR`).

- ``displacements.png``: q per DOF from ``plant_sim/truth`` (um, urad), with the measured
  ``sensors/position`` where recorded;
- ``currents.png``: coil currents M1..M10 from ``plant_sim/truth`` (A);
- ``controller_error.png``: reference minus feedback per DOF from ``controller/state`` (um, urad),
  with the mode and T_sigma.

Time axis: the amb sample time t_sample (s) of each message (simulation / table time).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from amb_msgs_py import DOF, MODES

from .figures import FigureResult, new_figure, save_figure
from .recording import Recording, read_recording

__all__ = ["plot_recording"]

_SCALE = (1e6, 1e6, 1e6, 1e6, 1e6)
_UNITS = ("um", "um", "um", "urad", "urad")


def _has(rec: Recording, topic: str) -> bool:
    try:
        return len(rec[rec.find(topic)]) > 0
    except KeyError:
        return False


def _displacements(rec: Recording, outdir) -> FigureResult:
    truth = rec.samples("plant_sim/truth")
    measured = rec.samples("sensors/position") if _has(rec, "sensors/position") else None
    fig = new_figure(8.0, 9.0)
    axes = fig.subplots(5, 1, sharex=True)
    data = {"t_s": truth.t_sample}
    for j, (ax, name) in enumerate(zip(axes, DOF)):
        if measured is not None:
            ax.plot(measured.t_sample, measured.column(name) * _SCALE[j], lw=0.5, color="0.6",
                    label="measured (sensors/position)")
        ax.plot(truth.t_sample, truth.column(name) * _SCALE[j], lw=0.8, label="true (plant)")
        ax.set_ylabel(f"{name} ({_UNITS[j]})")
        ax.grid(alpha=0.3)
        data[name] = truth.column(name)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("displacements per DOF", fontsize=10)
    summary = {"samples": int(truth.seq.size), "t_start_s": float(truth.t_sample[0]),
               "t_end_s": float(truth.t_sample[-1]),
               "max_abs": {n: float(np.max(np.abs(data[n]))) for n in DOF}}
    return FigureResult("displacements", "displacements per DOF",
                        save_figure(fig, outdir, "displacements"), data, summary)


def _currents(rec: Recording, outdir) -> FigureResult:
    truth = rec.samples("plant_sim/truth")
    names = [n for n in truth.names if n.startswith("i_")]
    fig = new_figure(8.0, 5.0)
    ax_s, ax_c = fig.subplots(2, 1, sharex=True)
    data = {"t_s": truth.t_sample}
    for name in names:
        ax = ax_c if name in ("i_M9", "i_M10") else ax_s
        ax.plot(truth.t_sample, truth.column(name), lw=0.7, label=name[2:])
        data[name] = truth.column(name)
    ax_s.set(ylabel="supporting (A)")
    ax_c.set(ylabel="centering (A)", xlabel="t (s)")
    for ax in (ax_s, ax_c):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=5, loc="upper right")
    fig.suptitle("coil currents", fontsize=10)
    summary = {"max_abs_a": {n: float(np.max(np.abs(data[n]))) for n in names}}
    return FigureResult("currents", "coil currents", save_figure(fig, outdir, "currents"), data,
                        summary)


def _controller_error(rec: Recording, outdir) -> FigureResult:
    state = rec.samples("controller/state")
    fig = new_figure(8.0, 9.0)
    axes = fig.subplots(5, 1, sharex=True)
    data = {"t_s": state.t_sample}
    for j, (ax, name) in enumerate(zip(axes, DOF)):
        err = state.column(f"err_{name}")
        ax.plot(state.t_sample, err * _SCALE[j], lw=0.8)
        ax.set_ylabel(f"e_{name} ({_UNITS[j]})")
        ax.grid(alpha=0.3)
        data[f"err_{name}"] = err
    mode = state.column("mode").astype(int)
    t_sigma = state.column("t_sigma_dz")
    changes = np.flatnonzero((np.diff(mode) != 0) | (np.abs(np.diff(t_sigma)) > 1e-12)) + 1
    for k in changes:
        for ax in axes:
            ax.axvline(state.t_sample[k], color="0.5", lw=0.6, ls=":")
    axes[-1].set_xlabel("t (s)")
    first = f"{MODES[mode[0]]}, T_sigma {t_sigma[0] * 1e3:.1f} ms"
    fig.suptitle(f"controller error (reference - feedback); start: {first}"
                 + (f"; {len(changes)} change(s) dotted" if changes.size else ""), fontsize=10)
    data["mode"] = mode
    data["t_sigma_dz_s"] = t_sigma
    summary = {"rms": {n: float(np.sqrt(np.mean(data[f"err_{n}"] ** 2))) for n in DOF},
               "modes": sorted({MODES[m] for m in mode}), "changes": int(changes.size)}
    return FigureResult("controller_error", "controller error per DOF",
                        save_figure(fig, outdir, "controller_error"), data, summary)


def plot_recording(path, outdir, progress: Callable[[int, int], None] | None = None
                   ) -> list[FigureResult]:
    """Draw the figures a recording has the topics for; returns them (data and summary)."""
    rec = read_recording(path, progress=progress)
    outdir = Path(outdir)
    results = []
    if _has(rec, "plant_sim/truth"):
        results += [_displacements(rec, outdir), _currents(rec, outdir)]
    if _has(rec, "controller/state"):
        results.append(_controller_error(rec, outdir))
    if not results:
        raise ValueError(f"{path}: neither plant_sim/truth nor controller/state recorded "
                         f"(topics: {', '.join(sorted(rec)) or 'none'})")
    return results
