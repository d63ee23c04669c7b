"""Time to accuracy: `orchestrate run pipelines/bench/time_to_accuracy.yaml` on a fresh workspace, for ESNet and
for ESNet-M, then the learning curve (test EPE, D1-all and, for ESNet-M, the occlusion-mask AUC against the
true occlusion, by iteration and by wall second) into docs/benchmarks.md, a figure and MLflow.

    python benchmarks/time_to_accuracy.py                       # both models, fresh workspaces under /tmp/tta
    python benchmarks/time_to_accuracy.py --arch esnet --set stages.sf.lr=2e-3 --keep --doc -   # a lever's A/B

Wall time is the whole `orchestrate run` (world generation, data check, training with its validations, the
final evaluation); the curve's seconds are the training stage's own (validations included).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipelines" / "bench" / "time_to_accuracy.yaml"
BEGIN, END = "<!-- time-to-accuracy:begin -->", "<!-- time-to-accuracy:end -->"
TARGETS = {"epe": 1.5, "d1_all": 10.0, "mask_auc": 0.90}


def orchestrate(*args: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("orchestrate")
    return subprocess.run([str(exe), *args], check=True, text=True, capture_output=True)


def run_one(arch: str, workspace: Path, overrides: list[str], keep: bool = False) -> dict:
    if workspace.exists() and not keep:
        shutil.rmtree(workspace)
    sets = [f"--set=model.arch={arch}", *(f"--set={o}" for o in overrides)]
    t0 = time.perf_counter()
    proc = orchestrate("-w", str(workspace), "run", str(PIPELINE), *sets)
    wall = time.perf_counter() - t0
    rows = json.loads(orchestrate("-w", str(workspace), "status", str(PIPELINE), *sets, "--json").stdout)
    by_stage = {r["stage"]: r for r in rows}
    train, final = by_stage["sf"], by_stage["sf_test"]

    import mlflow

    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{workspace.resolve()}/mlflow.db")
    history = {}
    for key in ("val/epe", "val/d1_all", "val/bad2", "val/mask_auc", "val/seconds"):
        history[key] = {m.step: m.value for m in client.get_metric_history(train["run_id"], key)}
    curve = [
        {"iteration": step, "seconds": history["val/seconds"].get(step),
         **{k.split("/")[1]: v.get(step) for k, v in history.items() if k != "val/seconds" and v}}
        for step in sorted(history["val/epe"])
    ]  # fmt: skip
    refined = by_stage.get("sf_test_refined", {}).get("metrics") or {}
    sgm = by_stage.get("sf_test_sgm", {}).get("metrics") or {}
    return {"arch": arch, "wall_s": wall, "curve": curve, "final": final["metrics"], "refined": refined, "sgm": sgm,
            "log_tail": proc.stdout[-2000:]}  # fmt: skip


def log_to_mlflow(results: list[dict], workspace: Path) -> None:
    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{workspace.resolve()}/benchmark.db")
    mlflow.set_experiment("time-to-accuracy-benchmark")
    for r in results:
        with mlflow.start_run(run_name=f"time_to_accuracy_{r['arch']}"):
            mlflow.log_params({"arch": r["arch"], "pipeline": str(PIPELINE.relative_to(ROOT)), "machine": machine()})
            mlflow.log_metric("wall_s", r["wall_s"])
            for p in r["curve"]:
                mlflow.log_metrics({f"curve/{k}": v for k, v in p.items() if k != "iteration" and v is not None},
                                   step=p["iteration"])  # fmt: skip
            mlflow.log_metrics({f"final/{k}": v for k, v in r["final"].items() if isinstance(v, (int, float))})


def figure(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for r in results:
        xs = [p["seconds"] / 60 for p in r["curve"]]
        axes[0].plot(xs, [p["epe"] for p in r["curve"]], marker="o", label=r["arch"])
        axes[1].plot(xs, [p["d1_all"] for p in r["curve"]], marker="o", label=r["arch"])
    for ax, name, target in ((axes[0], "test EPE (px)", 1.5), (axes[1], "test D1-all (%)", 10.0)):
        ax.axhline(target, color="grey", ls="--", lw=1, label=f"target {target:g}")
        ax.set_xlabel("training minutes (2-core CPU)")
        ax.set_ylabel(name)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def markdown(results: list[dict], command: str, figure_path: Path) -> str:
    lines = [
        BEGIN,
        f"**Time to accuracy** ({time.strftime('%Y-%m-%d %H:%M')}, {machine()}, `{command}`): "
        "`pipelines/bench/time_to_accuracy.yaml` on a fresh workspace each (world generation included in the wall).",
        "",
        "| model | wall s | final test EPE | D1-all % | bad-2 % | mask AUC | targets met "
        "| refined (`refine: 7, match: 8, passes: 2`): EPE / D1-all / bad-2 "
        "| predict's default (`sgm: true, refine: 7`): EPE / D1-all / bad-2 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        f = r["final"]
        met = [f.get("epe", 99) <= TARGETS["epe"], f.get("d1_all", 99) <= TARGETS["d1_all"]]
        if r["arch"] == "esnet_m":
            met.append(f.get("mask_auc", 0) >= TARGETS["mask_auc"])
        auc = f"{f['mask_auc']:.3f}" if "mask_auc" in f else "-"
        nan = float("nan")
        after = [f"{g['epe']:.3f} / {g['d1_all']:.2f} / {g['bad2']:.2f}" if g else "-"
                 for g in (r.get("refined") or {}, r.get("sgm") or {})]  # fmt: skip
        lines.append(
            f"| {r['arch']} | {r['wall_s']:.0f} | {f.get('epe', nan):.3f} | {f.get('d1_all', nan):.2f} "
            f"| {f.get('bad2', nan):.2f} | {auc} | {'yes' if all(met) else 'no'} | {after[0]} | {after[1]} |"
        )
    lines += ["", "Learning curve (validation on the 16 test pairs during training):", ""]
    lines += ["| model | iteration | train s | EPE | D1-all % | bad-2 % | mask AUC |", "|---|---|---|---|---|---|---|"]
    for r in results:
        for p in r["curve"]:
            auc = f"{p['mask_auc']:.3f}" if p.get("mask_auc") is not None else "-"
            lines.append(f"| {r['arch']} | {p['iteration']} | {p['seconds']:.0f} | {p['epe']:.3f} | "
                         f"{p['d1_all']:.2f} | {p.get('bad2', float('nan')):.2f} | {auc} |")  # fmt: skip
    lines += ["", f"![learning curve]({os.path.relpath(figure_path, ROOT / 'docs')})", "", END]
    return "\n".join(lines)


def write_doc(doc: Path, block: str) -> None:
    text = doc.read_text() if doc.exists() else ""
    if BEGIN in text and END in text:
        text = re.sub(re.escape(BEGIN) + r".*?" + re.escape(END), lambda _: block, text, flags=re.S)
    else:
        text = text.rstrip() + "\n\n## Time to accuracy\n\n" + block + "\n"
    doc.write_text(text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", action="append", choices=["esnet", "esnet_m", "fadnets"])
    p.add_argument("--workspace", type=Path, default=Path("/tmp/tta"), help="parent of the fresh workspaces")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--doc", type=Path, default=ROOT / "docs" / "benchmarks.md", help="'-' to skip")
    p.add_argument("--json", type=Path)
    p.add_argument("--keep", action="store_true",
                   help="reuse the workspace and its world (a lever's A/B; the wall then has no world)")  # fmt: skip
    p.add_argument("--add", type=Path, action="append", default=[],
                   help="also report the results of an earlier --json (runs measured one at a time)")  # fmt: skip
    args = p.parse_args()
    earlier = [r for path in args.add for r in json.loads(path.read_text())]
    results = []
    for arch in args.arch if args.arch is not None else ([] if args.add else ["esnet", "esnet_m"]):
        r = run_one(arch, args.workspace / arch, args.overrides, args.keep)
        print(json.dumps({k: v for k, v in r.items() if k != "log_tail"}), flush=True)
        results.append(r)
    if results:
        log_to_mlflow(results, args.workspace)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    results = earlier + results
    if str(args.doc) != "-":
        fig = ROOT / "docs" / "figures" / "time_to_accuracy.png"
        figure(results, fig)
        command = "python benchmarks/time_to_accuracy.py " + " ".join(sys.argv[1:])
        write_doc(args.doc, markdown(results, command.strip(), fig))


if __name__ == "__main__":
    main()
