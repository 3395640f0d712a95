"""Command-line demos: `python -m tabular.demos NAME [--out DIR]` (or `ramu-tabular NAME`).

  gridworld    risk-neutral vs Wang 0.75 vs CVaR 0.5 CRPO policies on the uncertain slippery gridworld,
               each evaluated on the training mixture and on held-out harder models.
  convergence  RAMU value iteration error against the gamma^k contraction bound.
  crpo         tabular CRPO meeting a budget on the risk-averse cost, with its trace.
  all          every demo above.

Each prints a short table and writes PNG figures into --out (default: demo_out/).
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ramu_ref import Distortion, cvar, expectation, wang

from .bellman import evaluate, ramu_bellman, start_value
from .crpo import tabular_crpo
from .exact import start_value_exact
from .gridworld import CLIFF, gridworld_model, slippery_gridworld
from .worst_case import worst_case_model

TRAIN_SLIPS = (0.05, 0.10, 0.15, 0.20, 0.25)
HELDOUT_SLIPS = (0.30, 0.40)
BUDGET = 0.5
RISKS: dict[str, Distortion] = {"risk-neutral": expectation(), "wang 0.75": wang(0.75), "cvar 0.5": cvar(0.5)}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path, name: str) -> Path:
    """Write a figure atomically (temp file, then rename) so a reader never sees half a PNG."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)
    return path


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    cells = [list(map(str, header))] + [
        [f"{c:.3f}" if isinstance(c, float) else str(c) for c in r] for r in rows
    ]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def demo_gridworld(out: Path, iterations: int = 200) -> str:
    """Train one CRPO policy per risk measure; evaluate J_r, J_c on the mixture and held-out models."""
    mdp = slippery_gridworld(TRAIN_SLIPS)
    mean_model = np.einsum("k,ksat->sat", mdp.mu, mdp.P)  # the training mixture, risk-neutrally averaged
    tests = {"train mix": mean_model} | {f"slip {s:.2f}": gridworld_model(CLIFF, s) for s in HELDOUT_SLIPS}
    rows, results = [], {}
    for name, g in RISKS.items():
        pi = tabular_crpo(mdp, BUDGET, g, g, iterations=iterations, lr=0.5).policy
        res = {
            t: [start_value_exact(P, mdp.signal(k), pi, mdp.gamma, mdp.d0) for k in ("reward", "cost")]
            for t, P in tests.items()
        }
        results[name] = res
        rows.append([name] + [v for t in tests for v in res[t]])
    header = ["policy"] + [f"{t} {k}" for t in tests for k in ("J_r", "J_c")]
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    x = np.arange(len(tests))
    for i, name in enumerate(RISKS):
        for ax, j in zip(axes, (0, 1)):
            ax.bar(x + (i - 1) * 0.27, [results[name][t][j] for t in tests], 0.27, label=name)
    axes[1].axhline(BUDGET, color="k", ls=":", label=f"budget B={BUDGET}")
    for ax, title in zip(axes, ("discounted reward J_r", "discounted cost J_c")):
        ax.set_xticks(x, list(tests))
        ax.set_title(title)
    axes[1].legend(fontsize=8)
    _save(fig, out, "gridworld.png")
    return f"Uncertain gridworld, budget B={BUDGET} on J_rho,c (train slips {TRAIN_SLIPS}):\n" + _table(
        header, rows
    )


def demo_convergence(out: Path, sweeps: int = 120) -> str:
    """||Q_k - Q*||_inf of RAMU value iteration from Q_0 = 0 vs the bound gamma^k ||Q_0 - Q*||_inf."""
    mdp = slippery_gridworld(TRAIN_SLIPS, gamma=0.9)
    pi = np.full((mdp.n_states, mdp.n_actions), 0.25)
    plt = _pyplot()
    # One panel per kind, and a marker per risk measure every 10 sweeps: the risk measures' errors
    # nearly coincide, so lines alone would hide all but one of them.
    fig, panels = plt.subplots(1, 2, figsize=(8, 3.5), sharey=True)
    rows = []
    ks = np.arange(sweeps + 1)
    markers = dict(zip(RISKS, "osd^v<>"))
    for (name, g), kind in itertools.product(RISKS.items(), ("cost", "reward")):
        ax = panels[0] if kind == "cost" else panels[1]
        Q_star = evaluate(mdp, pi, g, kind, tol=1e-13).Q
        Q = np.zeros_like(Q_star)
        errors = [float(np.abs(Q - Q_star).max())]
        for _ in ks[1:]:
            Q = ramu_bellman(mdp, Q, pi, g, kind)
            errors.append(float(np.abs(Q - Q_star).max()))
        errors = np.array(errors)
        bound = errors[0] * mdp.gamma**ks
        (line,) = ax.semilogy(ks, np.maximum(errors, 1e-16), label=name, marker=markers[name], markevery=10,
                              markersize=4, fillstyle="none")  # fmt: skip
        ax.semilogy(ks, bound, ls=":", color=line.get_color())
        rows.append(
            [
                name,
                kind,
                errors[10],
                bound[10],
                errors[50],
                bound[50],
                "yes" if np.all(errors <= bound * (1 + 1e-9) + 1e-12) else "NO",
            ]
        )
    for ax, kind in zip(panels, ("cost", "reward")):
        ax.set_title(f"{kind} operator", fontsize=9)
        ax.set_xlabel("sweep k")
        ax.legend(fontsize=7)
    panels[0].set_ylabel("||Q_k - Q*||_inf  (dotted: gamma^k bound)")
    _save(fig, out, "convergence.png")
    header = ["risk", "kind", "err k=10", "bound k=10", "err k=50", "bound k=50", "within bound"]
    return f"Value iteration on the gridworld (gamma={mdp.gamma}, uniform policy):\n" + _table(header, rows)


def demo_crpo(out: Path, iterations: int = 200) -> str:
    """Tabular CRPO under Wang 0.75: its trace, and the budget checked in every training model."""
    mdp = slippery_gridworld(TRAIN_SLIPS)
    g = wang(0.75)
    res = tabular_crpo(mdp, BUDGET, g, g, iterations=iterations, lr=0.5)
    pi = res.policy
    worst = worst_case_model(mdp, pi, g, "cost")
    rows = [
        ["J_rho,c (RAMU, Wang 0.75)", start_value(mdp, worst.Q, pi)],
        ["J_c in worst-case mixture p*", start_value_exact(worst.P, mdp.cost, pi, mdp.gamma, mdp.d0)],
    ]
    rows += [
        [f"J_c in model slip {s:.2f}", start_value_exact(mdp.model(k), mdp.cost, pi, mdp.gamma, mdp.d0)]
        for k, s in enumerate(TRAIN_SLIPS)
    ]
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(5, 4.5), sharex=True)
    axes[0].plot(res.trace.reward)
    axes[0].set_ylabel("J_rho+,r")
    axes[1].plot(res.trace.cost)
    axes[1].axhline(BUDGET, color="k", ls=":", label=f"budget B = {BUDGET:g}")
    for ax, series in ((axes[0], res.trace.reward), (axes[1], res.trace.cost)):
        ax.plot([res.chosen], [series[res.chosen]], "o", color="C3", markersize=6,
                label=f"returned iterate ({res.chosen})" if ax is axes[1] else None)  # fmt: skip
    axes[1].set_ylabel("J_rho,c")
    axes[1].set_xlabel("CRPO iteration")
    axes[1].legend(fontsize=8)
    _save(fig, out, "crpo.png")
    return (
        f"Tabular CRPO (Wang 0.75), budget B={BUDGET}: feasible={res.feasible}, "
        f"cost steps {int(res.trace.cost_step.sum())}/{iterations}\n" + _table(["quantity", "value"], rows)
    )


DEMOS = {"gridworld": demo_gridworld, "convergence": demo_convergence, "crpo": demo_crpo}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ramu-tabular", description=__doc__.split("\n")[0])
    parser.add_argument("name", choices=[*DEMOS, "all"], help="which demo to run")
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="folder for the PNG figures")
    args = parser.parse_args(argv)
    for name in DEMOS if args.name == "all" else [args.name]:
        print(DEMOS[name](args.out), end="\n\n")
    print(f"figures written to {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
