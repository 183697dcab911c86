"""What the results are measured against: the paper's Table 1 and the targets a learned model must reach.

`check_targets` reads an evaluation (pipeline.evaluate's JSON) and the learning summaries (pipeline.learning) and
says, target by target, whether it is met and by how much, so the report never states a success it did not
measure.
"""

from __future__ import annotations

from collections.abc import Sequence

# The paper's Table 1 (test set; Global MSE 1e-5, 35-step Edge-strain MSE 1e-3), as printed (rounded).
PAPER_TABLE1 = {
    "DiT-DDPM": {"5": 3.004, "15": 14.991, "20": 13.707, "35": 20.568, "edge35": 143.526},
    "GNN-Only": {"5": 1.314, "15": 6.615, "20": 5.830, "35": 15.460, "edge35": 6.975},
    "MeshPriorDiT-Balanced": {"5": 0.755, "15": 3.743, "20": 3.360, "35": 10.372, "edge35": 6.199},
    "MeshPriorDiT-MinMSE": {"5": 0.662, "15": 3.708, "20": 3.294, "35": 6.107, "edge35": 6.898},
}
# Reductions the paper's text quotes from its unrounded records (percent, Global MSE at 5/15/20/35 steps).
PAPER_REDUCTIONS = {
    "MeshPriorDiT-Balanced vs GNN-Only": {"5": 42.57, "15": 43.42, "20": 42.36, "35": 32.91},
    "MeshPriorDiT-MinMSE vs GNN-Only": {"5": 49.59, "15": 43.94, "20": 43.49, "35": 60.50},
    "MeshPriorDiT-Balanced vs DiT-DDPM": {"15": 75.03, "35": 49.57},
    "MeshPriorDiT-MinMSE vs DiT-DDPM": {"5": 77.95, "15": 75.26, "20": 75.97, "35": 70.31},
}
HOLD_FRACTION_15 = 0.3    # GNN-Only at most 0.3 x Hold-still at 15 steps
BALANCED_REDUCTION = 43.0  # Balanced at least 43 % below GNN-Only at 15 steps (the paper: 43.42 %)
EDGE_RATIO = 1.1          # Balanced's 35-step Edge-strain MSE at most 1.1 x GNN-Only's


def _global(methods: dict, label: str, group: str, h: int) -> float | None:
    if label not in methods:
        return None
    m = methods[label]["metrics"]
    node = m["overall"] if group == "overall" else m["per_task"].get(group)
    return None if node is None else float(node["global_mse"][str(h)])


def _edge(methods: dict, label: str, h: int) -> float | None:
    return None if label not in methods else float(methods[label]["metrics"]["overall"]["edge_mse"][str(h)])


def _target(name: str, met: bool | None, detail: str) -> dict:
    return {"target": name, "met": met, "detail": detail}


def below_everywhere(methods: dict, ours: str, base: str, horizons: Sequence[int], groups: Sequence[str]) -> dict:
    """Is `ours` below `base` in Global MSE at every horizon in every group? The worst ratio says by how much."""
    ratios = []
    for g in groups:
        for h in horizons:
            a, b = _global(methods, ours, g, h), _global(methods, base, g, h)
            if a is not None and b is not None and b > 0:
                ratios.append((a / b, g, h))
    if not ratios:
        return _target(f"{ours} below {base} at every horizon" + (" on every task" if len(groups) > 1 else ""),
                       None, f"not measured ({ours} or {base} missing)")
    worst = max(ratios)
    return _target(f"{ours} below {base} at every horizon" + (" on every task" if len(groups) > 1 else ""),
                   worst[0] < 1.0, f"worst ratio {worst[0]:.3f} ({worst[1]}, {worst[2]} steps; < 1 is below)")


def check_targets(evaluation: dict, learning: dict[str, dict]) -> list[dict]:
    methods, horizons = evaluation["methods"], evaluation["horizons"]
    tasks = ["overall", *[t for t in evaluation["task_names"]
                          if any(t in m["metrics"]["per_task"] for m in methods.values())]]
    out = [below_everywhere(methods, "GNN-Only", "Hold-still", horizons, tasks),
           below_everywhere(methods, "GNN-Only", "Constant-velocity", horizons, ["overall"])]
    h15 = 15 if 15 in horizons else None
    gnn15 = _global(methods, "GNN-Only", "overall", h15) if h15 else None
    hold15 = _global(methods, "Hold-still", "overall", h15) if h15 else None
    if gnn15 is None or hold15 is None:
        out.append(_target(f"GNN-Only <= {HOLD_FRACTION_15} x Hold-still at 15 steps", None, "not measured"))
    else:
        r = gnn15 / hold15
        out.append(_target(f"GNN-Only <= {HOLD_FRACTION_15} x Hold-still at 15 steps", r <= HOLD_FRACTION_15,
                           f"{r:.3f} x Hold-still"))
    bal15 = _global(methods, "MeshPriorDiT-Balanced", "overall", h15) if h15 else None
    if bal15 is None or gnn15 is None:
        out.append(_target(f"Balanced >= {BALANCED_REDUCTION:g} % below GNN-Only at 15 steps", None, "not measured"))
    else:
        red = 100.0 * (gnn15 - bal15) / gnn15
        out.append(_target(f"Balanced >= {BALANCED_REDUCTION:g} % below GNN-Only at 15 steps",
                           red >= BALANCED_REDUCTION, f"{red:.2f} % (the paper: 43.42 %)"))
    out.append(below_everywhere(methods, "MeshPriorDiT-Balanced", "GNN-Only", horizons, ["overall"]))
    for ours in ("MeshPriorDiT-Balanced", "MeshPriorDiT-MinMSE"):
        t = below_everywhere(methods, ours, "DiT-DDPM", horizons, ["overall"])
        t["target"] = f"DiT-DDPM above {ours} at every horizon"
        out.append(t)
    h_max = max(horizons)
    be, ge = _edge(methods, "MeshPriorDiT-Balanced", h_max), _edge(methods, "GNN-Only", h_max)
    if be is None or ge is None or ge == 0:
        out.append(_target(f"Balanced {h_max}-step Edge-strain <= {EDGE_RATIO} x GNN-Only's", None, "not measured"))
    else:
        out.append(_target(f"Balanced {h_max}-step Edge-strain <= {EDGE_RATIO} x GNN-Only's", be / ge <= EDGE_RATIO,
                           f"{be / ge:.3f} x GNN-Only (the paper: {6.199 / 6.975:.3f})"))
    for s in learning.values():
        p = s["plateau"]
        if p["flat"] is None:
            out.append(_target(f"{s['label']}: validation loss flat over the last fifth", None,
                               "fewer than two validations"))
        else:
            out.append(_target(f"{s['label']}: validation loss flat over the last fifth", bool(p["flat"]),
                               f"{100 * p['change']:+.1f} % from step {p['from_step']} to {p['to_step']}"
                               + (" of the continuation after its warm start" if s.get("warm_start") else "")
                               + ("" if p["flat"] else " (still falling: a longer budget would help)"
                                  if p["falling"] else " (rising)")))
    return out
