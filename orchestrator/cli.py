"""The `orchestrate` command line: one command per job.

Exit status: 0 success, 1 a stage failed, 2 bad input (pipeline, data, checkpoint), 3 the workspace is busy
(another process holds a lock: rerun with --wait), 130 stopped by SIGINT/SIGTERM (rerun to continue).
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

import click

from esnet.data.kinds import DATASET_KINDS, SYNTHETIC_KINDS
from esnet.errors import CheckpointLoadError, DataError
from orchestrator import __version__
from orchestrator.records import StageState

from .console import table
from .options import Size, device_option, refine_options, scale_option, seed_option, set_option
from .spec import load_pipelines

EXIT_FAILED, EXIT_BAD_INPUT, EXIT_BUSY, EXIT_STOPPED = 1, 2, 3, 130


def _fail(code: int, message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(code)


def _check_address(executor: str, address: str | None) -> None:
    if address is not None and executor != "ray":
        _fail(EXIT_BAD_INPUT, "--address names a Ray cluster: use it with --executor ray")


def _bad_input_types() -> tuple[type, ...]:
    """Exception types that mean bad input (esnet.errors imports nothing heavy: no torch here)."""
    from .distributed import RendezvousError
    from .ray_executor import ExecutorError
    from .spec import SpecError

    return (SpecError, DataError, CheckpointLoadError, ExecutorError, RendezvousError)


def handles_errors(fn):
    """Known failures become one line on stderr and an exit status; no traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from .runner import StageFailed, Stopped
        from .store import LockHeld

        try:
            return fn(*args, **kwargs)
        except LockHeld as exc:
            _fail(EXIT_BUSY, str(exc))
        except StageFailed as exc:
            _fail(EXIT_FAILED, str(exc))
        except (Stopped, KeyboardInterrupt) as exc:
            _fail(EXIT_STOPPED, str(exc) or "stopped")
        except Exception as exc:
            if isinstance(exc, _bad_input_types()):
                _fail(EXIT_BAD_INPUT, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            raise

    return wrapper


def _workspace_default(ctx: click.Context, _param, value: Path | None) -> Path | None:
    """A command's own --workspace, else the one given before the command (`orchestrate -w DIR run ...`)."""
    return value if value is not None else (ctx.find_root().obj or {}).get("workspace")


workspace_option = click.option(
    "--workspace", "-w", type=click.Path(file_okay=False, path_type=Path), default=None,
    callback=_workspace_default, help="Workspace folder (default: $ORCHESTRATE_WORKSPACE, else ./runs).",
)  # fmt: skip
nnodes_option = click.option(
    "--nnodes", type=click.IntRange(1, 1024), default=1, show_default=True,
    help="Machines a DDP stage spans (local executor); the others run `orchestrate join`.",
)  # fmt: skip
rdzv_option = click.option(
    "--rdzv-endpoint", metavar="HOST:PORT", default=None,
    help="With --nnodes: where the machines' torchrun meet (c10d; a port free on HOST).",
)  # fmt: skip


def _check_device(device: str) -> None:
    """Exit 2 with one line when CUDA is asked for on a machine without one."""
    from .evaluate import resolve_device

    try:
        resolve_device(device)
    except ValueError as exc:
        _fail(EXIT_BAD_INPUT, str(exc))


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110})
@click.version_option(__version__, prog_name="orchestrate")
@click.option("--workspace", "-w", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Workspace folder for the command that follows (it may also take --workspace itself).")  # fmt: skip
@click.pass_context
def main(ctx: click.Context, workspace: Path | None) -> None:
    """Train ESNet stereo networks through dataset schedules declared in YAML, tracked in MLflow.

    Typical use: `orchestrate plan pipelines/sf_ds_k.yaml`, `orchestrate run pipelines/sf_ds_k.yaml`, then
    `orchestrate compare pipelines/*.yaml` or `orchestrate ui`.
    """
    import logging

    ctx.obj = {"workspace": workspace}
    for name in ("mlflow", "alembic"):  # their INFO lines (store migrations) are noise on a terminal
        logging.getLogger(name).setLevel(logging.WARNING)


@main.command()
@click.argument("pipelines", nargs=-1, required=True, type=click.Path(dir_okay=False))
@workspace_option
@set_option
@seed_option
@click.option("--wait", is_flag=True, help="Wait for locks held by another process instead of refusing.")
@click.option("--nproc", type=click.IntRange(1, 1024), default=1, help="Run training stages under DDP (torchrun).")
@click.option("--skip-data-check", is_flag=True,
              help="Do not load every sample of real datasets first (bad ones then follow on_bad_sample).")  # fmt: skip
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: one stage after another, here. ray: each stage a Ray task, several at once.")  # fmt: skip
@click.option("--address", metavar="ADDR", default=None,
              help="With --executor ray: the cluster (host:port, 'auto'); default: start Ray here.")  # fmt: skip
@nnodes_option
@rdzv_option
@handles_errors
def run(pipelines, workspace, overrides, seeds, wait, nproc, skip_data_check, executor, address, nnodes, rdzv_endpoint):
    """Run pipelines: done stages are skipped, stages done by another schedule reused, interrupted ones resumed.

    Several pipelines given together run in order and share their common prefixes. Ctrl-C or SIGTERM
    checkpoints the running stage and stops; the same command continues. Every sample of the real datasets is
    loaded before anything is created (only those changed since an earlier check, from any workspace): a bad one
    stops here (exit 2) unless the stages reading it skip bad samples.
    """
    from .data import Datasets, check_real_data, record_checks
    from .distributed import Rendezvous
    from .ray_executor import RayExecutor
    from .runner import Runner, plan
    from .store import Workspace, workspace_path

    _check_address(executor, address)
    if nnodes > 1 and executor == "ray":
        _fail(EXIT_BAD_INPUT, "--nnodes is for the local executor: under Ray, --nproc ranks are placed across nodes")
    rdzv = Rendezvous(nnodes, rdzv_endpoint)
    # connected to by the data check if it reads anything, else by the runner
    on_ray = RayExecutor(address) if executor == "ray" else None
    specs = load_pipelines(pipelines, overrides, seeds)
    root = workspace_path(workspace)
    for spec in specs:  # real data must be readable before anything is created
        plan(spec, None, Datasets(None), strict_data=True)
    checked = [] if skip_data_check else check_real_data(specs, Workspace(root), click.echo, on_ray)
    ws = Workspace(root).create()
    record_checks(checked)

    def make_tracker():
        from .tracking import Tracker

        return Tracker(ws.root).open()  # connects and replays what an earlier run spooled

    runner = Runner(ws, make_tracker, ["orchestrate", *sys.argv[1:]], wait=wait, nproc=nproc, executor=executor,
                    address=address, rdzv=rdzv)  # fmt: skip
    runner.run(specs)
    click.echo(f"done; compare with: orchestrate compare {' '.join(pipelines)}" + _ws_flag(workspace))


@main.command()
@workspace_option
@click.option("--nproc", type=click.IntRange(1, 1024), default=1, show_default=True,
              help="DDP processes on this machine (the runner's --nproc).")  # fmt: skip
@nnodes_option
@rdzv_option
@handles_errors
def join(workspace, nproc, nnodes, rdzv_endpoint):
    """Lend this machine to the DDP stages of an `orchestrate run --nnodes M --rdzv-endpoint HOST:PORT` on another
    machine over the same workspace path; ends when that run ends (Ctrl-C to leave sooner)."""
    from .distributed import Rendezvous
    from .distributed import join as join_run
    from .store import Workspace, workspace_path

    if nnodes < 2:
        _fail(EXIT_BAD_INPUT, "orchestrate join takes part in a run across machines: give --nnodes (2 or more)")
    sys.exit(join_run(Workspace(workspace_path(workspace)), nproc, Rendezvous(nnodes, rdzv_endpoint), click.echo))


def _ws_flag(workspace) -> str:
    return f" --workspace {workspace}" if workspace else ""


@main.command(name="plan")
@click.argument("pipelines", nargs=-1, required=True, type=click.Path(dir_okay=False))
@workspace_option
@set_option
@seed_option
@handles_errors
def plan_cmd(pipelines, workspace, overrides, seeds):
    """Show what `run` would do (run, resume, reuse, skip) without running anything or needing the data."""
    from .data import Datasets
    from .runner import plan
    from .store import Workspace, workspace_path

    ws = Workspace(workspace_path(workspace))
    earlier: dict[str, str] = {}  # key -> "pipeline:stage" that this same run computes first
    counts: dict[str, int] = {}
    for spec in load_pipelines(pipelines, overrides, seeds):
        model = f"{spec.model.arch} x{spec.model.width}" if spec.model_label != "sgbm" else "sgbm"
        click.echo(f"{spec.name}  seed {spec.seed}  schedule {spec.schedule}  model {model}")
        rows = [["stage", "kind", "from", "data", "key", "action"]]
        for p in plan(spec, ws if ws.exists else None, Datasets(None), strict_data=False):
            action, note = _ACTIONS[p.state], p.note
            if p.state in (StageState.RUN, StageState.RESUME) and p.key in earlier:
                action, note = _ACTIONS[StageState.REUSE], f"from {earlier[p.key]}, computed earlier in this run"
            elif p.state in (StageState.RUN, StageState.RESUME, StageState.UNKNOWN) and p.key:
                earlier[p.key] = f"{spec.name}:{p.name}"
            counts[action] = counts.get(action, 0) + 1
            start = p.upstream or _checkpoint_name(spec, p.name)
            rows.append([p.name, p.kind, start, p.data, p.key or "?", action + (f"  {note}" if note else "")])
        click.echo(table(rows, indent="  "))
    click.echo("in all: " + ", ".join(f"{n} {a}" for a, n in sorted(counts.items())))


def _checkpoint_name(spec, stage: str) -> str:
    """The `from` column of a stage that starts from a file (`from_checkpoint:`): the file's name."""
    path = spec.stages[stage].from_checkpoint
    return f"file:{path.name}" if path is not None else "-"


_STATUS_METRICS = ("epe", "d1_all", "mask_auc", "val_epe", "val_d1_all", "bench_ms", "steps")
_ACTIONS = {
    StageState.DONE: "skip (done)",
    StageState.REUSE: "reuse",
    StageState.RESUME: "resume",
    StageState.RUN: "run",
    StageState.UNKNOWN: "run",
}


@main.command()
@click.argument("pipelines", nargs=-1, type=click.Path(dir_okay=False))
@workspace_option
@set_option
@seed_option
@click.option("--json", "as_json", is_flag=True, help="A JSON list of {pipeline, seed, stage, key, state, ...}.")
@handles_errors
def status(pipelines, workspace, overrides, seeds, as_json):
    """Each stage's state, key, checkpoint, MLflow run id and metrics (all pipelines run in the workspace when
    none is given)."""
    from .status import collect

    rows = collect(pipelines, workspace, overrides, seeds)
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    lines = [["pipeline", "seed", "stage", "state", "key", "run id", "metrics"]]
    for r in rows:
        shown = [k for k in _STATUS_METRICS if k in r["metrics"]]
        metrics = ", ".join(f"{k}={r['metrics'][k]:.4g}" for k in shown)
        lines.append([r["pipeline"], r["seed"], r["stage"], r["state"], r["key"] or "?", r["run_id"] or "-", metrics])
    click.echo(table(lines) if rows else "nothing has run in this workspace yet")


@main.command()
@click.argument("pipelines", nargs=-1, required=True, type=click.Path(dir_okay=False))
@workspace_option
@click.option("--metric", "metrics", multiple=True, help="Metric column(s), e.g. eval/d1_all (default: all eval).")
@click.option("--format", "fmt", type=click.Choice(["table", "markdown", "csv", "json"]), default="table")
@click.option("--baseline", metavar="PIPELINE",
              help="Add each row's difference from this pipeline (file or name) in the first metric, paired by "
                   "seed: mean ± std over the seeds both ran.")  # fmt: skip
@set_option
@seed_option
@handles_errors
def compare(pipelines, workspace, metrics, fmt, baseline, overrides, seeds):
    """Compare schedules: one row per pipeline, final metrics as mean ± std over seeds, compute and reuse savings.
    With --set/--seed: the runs of that variant only (as `run` was given them)."""
    from .compare import compare_table

    try:
        click.echo(compare_table(pipelines, workspace, metrics, fmt, baseline, overrides, seeds))
    except ValueError as exc:  # an unknown --baseline
        _fail(EXIT_BAD_INPUT, str(exc))


@main.command()
@click.option("--checkpoint", type=click.Path(dir_okay=False, path_type=Path),
              help="The network to score (method network; not with --method sgbm).")  # fmt: skip
@click.option("--method", type=click.Choice(["network", "sgbm"]), default="network", show_default=True,
              help="sgbm: OpenCV's StereoSGBM (MODE_HH, holes filled), the classical baseline.")  # fmt: skip
@click.option("--data", "data", required=True, metavar="KIND=ROOT[:SPLIT]",
              help=f"kind: {', '.join(DATASET_KINDS)}.")  # fmt: skip
@click.option("--protocol", type=click.Choice(["devkit", "authors"]), default="devkit", show_default=True,
              help="authors: the authors' code's EPE range, resizing, padding and batch averaging "
                   "(sceneflow, drivingstereo, kitti2015; docs/protocols.md).")  # fmt: skip
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write metrics and pairs.")
@click.option("--save-predictions", type=click.Path(file_okay=False, path_type=Path),
              help="One file per pair, in --format.")  # fmt: skip
@click.option("--format", "prediction_format", type=click.Choice(["pfm", "kitti"]), default="pfm", show_default=True,
              help="--save-predictions as float32 PFM (DIR/<id>.pfm), or kitti: the KITTI submission layout "
                   "DIR/disp_0/NNNNNN_10.png, uint16 disparity x 256 (other data: named by pair index).")  # fmt: skip
@click.option("--visualize", type=click.Path(file_okay=False, path_type=Path),
              help="One PNG per pair: prediction, truth, error; esnet_m's learned vs true occlusion.")  # fmt: skip
@click.option("--max-pairs", type=click.IntRange(1), default=None)
@scale_option("1")
@refine_options(0, 0, 1, False)
@device_option
@handles_errors
def evaluate(
    checkpoint, method, data, protocol, json_out, save_predictions, prediction_format, visualize, max_pairs, scale,
    refine, match, passes, sgm, device,
):  # fmt: skip
    """Score a checkpoint (or, with --method sgbm, OpenCV's StereoSGBM) on a dataset with the KITTI devkit metrics
    (pooled over pairs), or with --protocol authors as the authors' code scores it."""
    from .evaluate import evaluate_checkpoint

    if method == "network" and checkpoint is None:
        _fail(EXIT_BAD_INPUT, "--checkpoint PATH is needed to score a network (or give --method sgbm)")
    if method == "sgbm" and checkpoint is not None:
        _fail(EXIT_BAD_INPUT, "--method sgbm runs OpenCV's StereoSGBM, which takes no --checkpoint (remove it)")
    if method == "network":
        _check_device(device)
    report = evaluate_checkpoint(checkpoint, data, save_predictions, max_pairs, visualize, method, protocol, device,
                                 prediction_format, scale, refine, match, passes, sgm)  # fmt: skip
    for k, v in report["metrics"].items():
        click.echo(f"{k:>24}  {v:.4f}")
    if json_out:
        json_out.write_text(json.dumps(report, indent=2))


@main.command()
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.argument("left", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("right", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help=".pfm (float32) or .png (uint16, disparity x 256, KITTI's encoding).")  # fmt: skip
@scale_option("auto")
@refine_options(7, 0, 1, True)
@device_option
@handles_errors
def predict(checkpoint, left, right, out, scale, refine, match, passes, sgm, device):
    """Predict the disparity of one stereo pair (any size)."""
    from .evaluate import predict_pair

    _check_device(device)
    d, factor = predict_pair(checkpoint, left, right, out, device, scale, refine, match, passes, sgm)
    click.echo(f"{out}: {d.shape[1]}x{d.shape[0]}, disparity {d.min():.2f}..{d.max():.2f} px (scale {factor:.3g}, "
               f"refine {refine}, match {match}, passes {passes}, sgm {'on' if sgm else 'off'})")  # fmt: skip


@main.command(name="export")
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A model checkpoint of ours (a stage's final.pt, or import-weights' output).")  # fmt: skip
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="The .onnx file to write.")
@click.option("--size", default="384x1280", show_default=True, metavar="HxW",
              help="Input size of the graph, multiples of 64 (pad and crop around it, as `predict` does).")  # fmt: skip
@click.option("--tolerance", type=click.FloatRange(0), default=0.01, show_default=True,
              help="Largest |onnxruntime - PyTorch| difference (px) accepted; beyond it, no file.")  # fmt: skip
@handles_errors
def export_cmd(checkpoint, out, size, tolerance):
    """Export a trained network to ONNX: inputs `left`, `right` (1, 3, H, W), ImageNet-normalised; output
    `disparity` (1, 1, H, W), full-resolution pixels. onnxruntime runs the file on random and on rendered stereo
    inputs before it is written (atomically), and the largest difference from PyTorch is printed."""
    from esnet.export import ExportError, export_onnx, missing_dependencies, parse_size

    missing = missing_dependencies()
    if missing:
        _fail(EXIT_BAD_INPUT, missing)
    from esnet.models import load_model

    try:
        hw = parse_size(size)
        model = load_model(checkpoint)
        parity = export_onnx(model, out, hw, tolerance)
    except ExportError as exc:
        _fail(EXIT_BAD_INPUT, str(exc))
    click.echo(
        f"{out}: {model.arch} width {model.width:g}, input {hw[0]}x{hw[1]}, max |onnxruntime - pytorch| "
        f"{parity.max_abs_diff:.6f} px (random {parity.random:.6f}, rendered {parity.rendered:.6f}; "
        f"tolerance {tolerance:g})"
    )


AUTHORS_ARCHS = {"fadnets": "DispNetC", "esnet": "ESNet", "esnet_m": "ESNet_M"}  # ours -> their class


@main.command(name="import-weights")
@click.option("--from-authors", "source", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A checkpoint of the authors' code (macrohuang1993/ESNet): {'state_dict': ...}, keys with "
                   "nn.DataParallel's `module.` or without.")  # fmt: skip
@click.option("--arch", required=True, type=click.Choice(list(AUTHORS_ARCHS)),
              help="Their network: fadnets (their DispNetC), esnet (ESNet) or esnet_m (ESNet_M).")  # fmt: skip
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The model checkpoint of ours to write (.pt): for evaluate, predict, export and a "
                   "pipeline's `from_checkpoint:`.")  # fmt: skip
@handles_errors
def import_weights(source, arch, out):
    """Turn a checkpoint of the authors' code into one of ours: their layer names become ours and conv3_1's input
    channels are reordered, so the network predicts what theirs predicts. Loaded weights_only (nothing in the
    file runs); an unknown layout, a missing or unexpected tensor or a shape mismatch is refused (exit 2), naming
    the tensor. The output (written atomically) records the source file and its sha256."""
    if not out.parent.is_dir():
        _fail(EXIT_BAD_INPUT, f"--out {out}: folder {out.parent} does not exist (create it first)")
    if os.path.realpath(out) == os.path.realpath(source) or (
        out.exists() and source.exists() and os.path.samefile(out, source)
    ):
        _fail(EXIT_BAD_INPUT, f"--out {out} is the --from-authors file: write the import to another file")
    from esnet.models import load_authors_checkpoint, save_model

    from .store import sha256_file

    model = load_authors_checkpoint(source, arch)  # refuses first: a missing or foreign file is one line
    sha = sha256_file(source)
    meta = {"imported_from": "authors", "authors_class": AUTHORS_ARCHS[arch],
            "source_path": str(source.resolve()), "source_sha256": sha}  # fmt: skip
    save_model(model, out, **meta)
    tensors = len(model.state_dict())
    click.echo(
        f"{out}: {arch} width {model.width:g} ({tensors} tensors) from the authors' {AUTHORS_ARCHS[arch]} in "
        f"{source} (sha256 {sha[:16]}...)"
    )


@main.command()
@workspace_option
@handles_errors
def sync(workspace):
    """Replay tracking operations spooled while MLflow was unreachable.

    Exit status 1 while operations stay spooled (MLflow still unreachable: run it again later), 2 when the
    workspace's SQLite store is damaged (the message says how to recover).
    """
    from .store import workspace_path
    from .tracking import Tracker, store_damage

    root = workspace_path(workspace)
    damage = store_damage(root)
    if damage:
        _fail(EXIT_BAD_INPUT, damage)
    tracker = Tracker(root)
    try:
        report = tracker.sync()
    finally:
        tracker.close()
    click.echo(f"synced: {report}")
    if report.remaining:
        why = f" ({report.error})" if report.error else ""
        _fail(EXIT_FAILED, f"{report.remaining} tracking operations still spooled in {tracker.spool_dir}{why}; "
                           "run `orchestrate sync` again once MLflow answers")  # fmt: skip


def _check_port_free(host: str, port: int) -> None:
    """Exit 2 with one line when ``host:port`` cannot be bound (in use, or not an address of this machine). With
    SO_REUSEADDR, as uvicorn sets it, a port in TIME_WAIT is free: only a listener (another UI, server) is in use."""
    import errno
    import socket

    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError) as exc:
        _fail(EXIT_BAD_INPUT, f"--host {host}: not an address ({exc})")
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                _fail(EXIT_BAD_INPUT, f"port {port} on {host} is already in use: stop what serves it or pick --port")
            _fail(EXIT_BAD_INPUT, f"cannot listen on {host}:{port} ({exc.strerror or exc})")


@main.command(context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
@workspace_option
@click.option("--host", default="127.0.0.1", show_default=True, help="Interface to bind (loopback by default).")
@click.option("--port", type=click.IntRange(1, 65535), default=5000, show_default=True)
@click.argument("mlflow_args", nargs=-1, type=click.UNPROCESSED)
@handles_errors
def ui(workspace, host, port, mlflow_args):
    """Start the MLflow UI on the workspace's tracking store.

    Other options go to `mlflow ui` unchanged and win over ours (e.g. `--workers 4`, `--allowed-hosts H`).
    With MLFLOW_TRACKING_URI set to a tracking server (http/https), that server already serves the UI:
    its URL is printed and nothing is started.
    """
    from .store import workspace_path
    from .tracking import ensure_store, tracking_uri

    root = workspace_path(workspace)
    uri = tracking_uri(root)
    if uri.startswith(("http://", "https://")):
        click.echo(f"MLflow UI on {uri} (MLFLOW_TRACKING_URI's server serves it; not starting another)")
        if mlflow_args:
            click.echo(f"note: not used: {' '.join(mlflow_args)}", err=True)
        return
    if uri.startswith("sqlite"):
        from .tracking import store_damage

        if damage := store_damage(root):  # a truncated mlflow.db: one line and the recovery, not a traceback
            _fail(EXIT_BAD_INPUT, damage)
    _check_port_free(host, port)
    if uri.startswith("sqlite"):
        ensure_store(root)
    # This interpreter's MLflow, not whatever `mlflow` PATH finds (none, without an activated venv). One worker:
    # a UI for one user; `--workers N` among the extra options overrides it (click keeps an option's last value).
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", host, "--port", str(port)]
    cmd += ["--workers", "1"]
    if uri.startswith("sqlite"):
        cmd += ["--default-artifact-root", (root / "mlartifacts").as_uri()]
    cmd += list(mlflow_args)
    click.echo(f"MLflow UI on http://{host}:{port} (store {uri})")
    os.execv(cmd[0], cmd)


@main.group()
def data():
    """Synthetic stereo worlds and dataset checks."""


@data.command()
@click.argument("kind", type=click.Choice(SYNTHETIC_KINDS))
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--pairs", type=click.IntRange(1, 100_000), default=200, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--size", type=Size(), default=None, help="Image size (default: the real dataset's).")
@click.option("--test-pairs", type=click.IntRange(1, 100_000), default=None, help="Default: pairs // 10, at least 2.")
@click.option("--floors", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="sceneflow: the share of flying training scenes given a ground plane.")  # fmt: skip
@handles_errors
def synth(kind, out, pairs, seed, size, test_pairs, floors):
    """Write a synthetic world in KIND's real on-disk layout (as a pipeline's `synthetic:` dataset would)."""
    from esnet.data.synthetic import generate

    try:  # its checks come before it writes anything
        summary = generate(kind, out, pairs, seed, size, test_pairs, progress=True, floors=floors)
    except (ValueError, FileExistsError) as exc:
        _fail(EXIT_BAD_INPUT, str(exc))
    click.echo(json.dumps(summary, default=str))


@data.command()
@click.argument("kind", type=click.Choice(DATASET_KINDS))
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--split", default=None, help="Split to check (default: the kind's first).")
@click.option("--workers", type=click.IntRange(1, 1024), default=None,
              help="Processes reading samples (default: the available cores; 1 = in this process).")  # fmt: skip
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="ray: read as Ray tasks (--workers at a time, default: the cluster's CPUs).")  # fmt: skip
@click.option("--address", metavar="ADDR", default=None, help="With --executor ray: the cluster (default: start one).")
@handles_errors
def check(kind, root, split, workers, executor, address):
    """Load every sample of a dataset: counts, disparity ranges, valid-pixel density; exit 2 listing bad files.

    Only samples whose files changed (size, mtime) since an earlier check, or that were bad, are read again: a
    manifest per dataset root lives in $ESNET_CACHE_DIR, else $XDG_CACHE_HOME/esnet, else ~/.cache/esnet.
    """
    from .evaluate import check_dataset
    from .ray_executor import RayExecutor

    _check_address(executor, address)
    report, bad = check_dataset(kind, root, split, workers, RayExecutor(address) if executor == "ray" else None)
    click.echo(report)
    if bad:
        for line in bad:
            click.echo(f"bad: {line}", err=True)
        sys.exit(EXIT_BAD_INPUT)


@main.command()
@click.argument("search_file", type=click.Path(dir_okay=False))
@workspace_option
@click.option("--full", is_flag=True, help="Also run every candidate to the full budget: is the search's winner "
              "the full-budget one, and the compute saved, measured rather than estimated.")  # fmt: skip
@click.option("--wait", is_flag=True, help="Wait for locks held by another process instead of refusing.")
@click.option("--skip-data-check", is_flag=True, help="As for `orchestrate run`.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="What runs each rung's pipelines, as for `orchestrate run`.")  # fmt: skip
@click.option("--address", metavar="ADDR", default=None, help="With --executor ray: the cluster (host:port, 'auto').")
@handles_errors
def search(search_file, workspace, full, wait, skip_data_check, executor, address):
    """Successive halving over candidate schedules (SEARCH_FILE: `candidates`, `metric`, `eta`, `budgets`; see
    orchestrator/spec/search.py): every candidate at the first budget, the best 1/eta continued from their
    checkpoints at the next, ...; the last rung, at the full budget, names the winner. Each rung's pipelines are
    written to <workspace>/search/<name>/rung-<r>/ (for `compare`) and run as `run` runs them; prints each
    rung's table, the winner and the compute against every candidate run whole. Rerun to continue."""
    from .search import search_command

    _check_address(executor, address)
    search_command(search_file, workspace, full, wait, skip_data_check, executor, address, click.echo)


if __name__ == "__main__":
    main()
