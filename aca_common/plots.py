"""Figures: align.py's Q-vs-action plot (the paper's Figure 1 layout), and the one colour each method has
in every figure (report.py's Figure 2)."""

from __future__ import annotations

import numpy as np


def plot_q_vs_action(path, x: np.ndarray, rows) -> list:
    """One row of panels per state, one panel per action dim. `rows`: (state name, [(offline Q or
    None, aligned Q, the dataset's action value) per dim]), each Q over the action values `x`.
    The offline Q on the left axis, the aligned Q on the right (their scales differ, so no tick
    values, as the paper's Figure 1 has none), the dataset action as a dashed line. Returns each
    panel's (left, right) y-axis names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_dims = len(rows[0][1])
    fig, axes = plt.subplots(len(rows), n_dims, figsize=(3.0 * n_dims, 2.6 * len(rows)), squeeze=False)
    names = []
    for r, (name, curves) in enumerate(rows):
        for j, (q_off, q_al, a_data) in enumerate(curves):
            ax = axes[r, j]
            if q_off is not None:
                ax.plot(x, q_off, color="tab:blue")
            ax.set_yticks([])
            ax2 = ax.twinx()
            ax2.plot(x, q_al, color="tab:red")
            ax2.set_yticks([])
            ax.axvline(a_data, color="k", ls="--", lw=0.8)
            ax.set_title(f"a[{j}] ({name})", fontsize=8)
            ax.set_ylabel("offline Q" if q_off is not None else "", color="tab:blue", fontsize=8)
            ax2.set_ylabel("aligned Q", color="tab:red", fontsize=8)
            names.append((ax.get_ylabel(), ax2.get_ylabel()))
            if r == len(rows) - 1:
                ax.set_xlabel(f"action a[{j}]")
    handles = [plt.Line2D([], [], color="tab:blue"), plt.Line2D([], [], color="tab:red"),
               plt.Line2D([], [], color="k", ls="--")]
    fig.legend(handles, ["offline Q (left axis)", "aligned Q (right axis)", "dataset action"], loc="lower center",
               ncol=3)
    fig.suptitle("Offline Q vs aligned Q; " + ", ".join(f"row {i + 1}: {n} state" for i, (n, _) in enumerate(rows)))
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return names


# One colour per method in every figure the project draws: the paper's scheme (Figure 2) for its
# methods, AWAC orange; a variant of a method ("SAC->ACA [critic_lr=3e-05]", "... (30,000 steps)")
# keeps its method's colour and is told apart by its line style.
METHOD_COLORS = {"SAC->ACA": "#2ca02c", "SAC->SAC": "#1f77b4", "CQL->BR": "#9467bd", "CQL->SAC": "#e377c2",
                 "AWAC": "#ff7f0e", "CQL->ACA": "#17becf", "SAC->ACA (BC only)": "#bcbd22",
                 "SAC->ACA (R init by Q)": "#8c564b", "SAC": "#7f7f7f", "SAC->BR": "#d62728"}
VARIANT_STYLES = ("--", ":", "-.", (0, (5, 1, 1, 1)), (0, (1, 3)))


def method_base(method: str) -> str:
    """The method a label names, less its variant's flags and length: "SAC->ACA [k0=0.5] (30,000 steps)"
    -> "SAC->ACA"."""
    m = method.split(" [")[0]
    return m if m in METHOD_COLORS else m.split(" (")[0]


def method_styles(methods) -> dict:
    """method -> (colour, line style): the method's fixed colour (grey for one the table lacks), a solid
    line for the method itself and the next of VARIANT_STYLES for each of its variants, in order."""
    out, used = {}, {}
    for m in methods:
        base = method_base(m)
        colour = METHOD_COLORS.get(base, "#444444")
        if m == base:
            out[m] = (colour, "-")
        else:
            i = used.get(base, 0)
            used[base] = i + 1
            out[m] = (colour, VARIANT_STYLES[i % len(VARIANT_STYLES)])
    return out
