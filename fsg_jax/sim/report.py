"""The report of a simulated-trials run: accuracies with Wilson intervals, tables, results files, the strip.

Report (per model): A_Sem = fingers closed on the target, A_SemGR = target lifted and held, A_AgnGR = any
object lifted and held, each with counts and 95 % Wilson intervals; outcome counts; table.md, table.csv,
results.json (config, physics, timings, every attempt), attempts.csv and strip.png (query with the grasp,
then before / at closure / after lift from an oblique camera, for the first `strip_attempts` attempts).
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict

import numpy as np

from fsg_jax.data.synth_writers import write_png
from fsg_jax.eval.metrics import accuracy_cell
from fsg_jax.sim.gripper import OUTCOMES

# ---------------------------------------------------------------------------------------------------------
# summary and report

METRIC_KEYS = (("A_Sem", "closed_on_target"), ("A_SemGR", "target_lifted"), ("A_AgnGR", None))


def summarize(attempts: list[dict]) -> dict:
    """The three physical accuracies (counts, fraction, 95 % Wilson interval) and the outcome counts."""
    n = len(attempts)
    out = {}
    for name, key in METRIC_KEYS:
        ok = sum(bool(a["lifted_bodies"]) if key is None else bool(a[key]) for a in attempts)
        out[name] = accuracy_cell(ok, n)
    out["outcomes"] = {o: sum(a["outcome"] == o for a in attempts) for o in OUTCOMES}
    return out


def config_dict(cfg) -> dict:
    """A `fsg_jax.sim.protocol.TrialConfig` as JSON-ready values."""
    d = asdict(cfg)
    d["resolution"] = list(cfg.resolution)
    d["strip_resolution"] = list(cfg.strip_resolution)
    d["camk"] = cfg.camk.round(6).tolist()
    return d


def table_rows(results_by_model: dict) -> list[dict]:
    rows = []
    for model, res in results_by_model.items():
        s = res["summary"]
        row = {"model": model, "attempts": s["A_Sem"]["n"]}
        for name, _ in METRIC_KEYS:
            cell = s[name]
            row[name] = cell["correct"]
            row[f"{name}_pct"] = round(100 * cell["accuracy"], 2) if cell["n"] else math.nan
            row[f"{name}_ci95"] = [round(100 * cell["ci_low"], 1), round(100 * cell["ci_high"], 1)]
        row.update(s["outcomes"])
        row["wall_s"] = res["timing_s"]["total"]
        rows.append(row)
    return rows


def table_markdown(results_by_model: dict) -> str:
    lines = ["| model | attempts | A_Sem | A_SemGR | A_AgnGR | semantic / agnostic / dropped / miss | wall s |",
             "|---|---|---|---|---|---|---|"]
    for r in table_rows(results_by_model):
        cells = [f"{r[f'{m}_pct']:.1f} % ({r[m]}/{r['attempts']}) [{r[f'{m}_ci95'][0]:.1f}, {r[f'{m}_ci95'][1]:.1f}]"
                 for m, _ in METRIC_KEYS]
        lines.append(f"| {r['model']} | {r['attempts']} | " + " | ".join(cells)
                     + f" | {r['semantic']} / {r['agnostic']} / {r['dropped']} / {r['miss']} | {r['wall_s']:.0f} |")
    lines.append("")
    lines.append("A_Sem: fingers closed on the target; A_SemGR: target lifted 0.2 m and held; A_AgnGR: any object "
                 "lifted and held. Percent (count/attempts) [95 % Wilson interval]. Paper, real robot (FSG-Net): "
                 "38.38 / 32.32 / 69.70 %.")
    return "\n".join(lines) + "\n"


def write_report(results: dict, model: str, out_dir: str) -> dict:
    """table.md / table.csv / results.json / attempts.csv / strip.png under `out_dir`; returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {k: os.path.join(out_dir, f) for k, f in (("markdown", "table.md"), ("csv", "table.csv"),
                                                        ("json", "results.json"), ("attempts", "attempts.csv"),
                                                        ("strip", "strip.png"))}
    by_model = {model: results}
    with open(paths["markdown"], "w") as f:
        f.write(table_markdown(by_model))
    rows = table_rows(by_model)
    with open(paths["csv"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(paths["json"], "w") as f:
        json.dump({"model": model, **{k: v for k, v in results.items() if k != "strip"}}, f, indent=1, default=_json_default)
    fields = ["trial", "target_index", "target_class", "visible_px", "outcome", "closed_on_target", "target_lifted",
              "lifted_classes", "approach_blocked", "opening_commanded_m", "opening_after_close_m", "sim_steps"]
    with open(paths["attempts"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results["attempts"])
    if results.get("strip"):
        write_strip(results["strip"], paths["strip"])
    else:
        paths.pop("strip")
    return paths


def write_tables(results_by_model: dict, out_dir: str) -> dict:
    """One physical table over several models ({name: run_trials results}): sim_table.md / .csv / .json."""
    os.makedirs(out_dir, exist_ok=True)
    rows = table_rows(results_by_model)
    paths = {"markdown": os.path.join(out_dir, "sim_table.md"), "csv": os.path.join(out_dir, "sim_table.csv"),
             "json": os.path.join(out_dir, "sim_table.json")}
    with open(paths["markdown"], "w") as f:
        f.write(table_markdown(results_by_model))
    with open(paths["csv"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(paths["json"], "w") as f:
        json.dump({name: {"summary": r["summary"], "timing_s": r["timing_s"], "config": r["config"]}
                   for name, r in results_by_model.items()}, f, indent=1, default=_json_default)
    return paths


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj)}")


def write_strip(strip: list[dict], path: str) -> None:
    """One row per attempt: query + grasp | before | at closure | after lift, with a title line."""
    import cv2

    rows = []
    for item in strip:
        panels = [item.get(k) for k in ("before", "closure", "lift")]
        h = next((p.shape[0] for p in panels if p is not None), 160)
        query = cv2.resize(item["query"], (int(round(item["query"].shape[1] * h / item["query"].shape[0])), h))
        panels = [query] + [p if p is not None else np.zeros((h, h, 3), np.uint8) for p in panels]
        row = np.concatenate(panels, axis=1)
        title = np.full((18, row.shape[1], 3), 255, np.uint8)
        cv2.putText(title, item["title"] + "   (query+grasp | before | closure | lift)", (4, 13), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([title, row], axis=0))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    write_png(path, cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
