"""Running pipelines: plan each stage (skip, reuse, resume, run), run it under its lock, record it atomically.

State of a stage, by its key's folder in the workspace:
  done     record.json exists (and matches final.pt): skipped if this pipeline already recorded it, else reused
  resume   training states exist but no record: continue from the newest intact one
  run      nothing yet
A pipeline run is one MLflow parent run per (pipeline, seed) with one child run per stage; an interrupted
pipeline run continues its parent run and its stages' child runs.

Executors: `local` runs the stages one after another in this process (a DDP stage under torchrun). `ray` hands
each stage's computation to Ray (orchestrator.ray_executor) and runs the pipelines, and the stages of a pipeline
whose upstream is done, in threads of this process: everything else (plan, locks, records, MLflow) is the same
code. Threads needing the same stage key take turns (`_claim`): the first runs it, the others reuse it.
"""

from __future__ import annotations

import json
import shlex
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

from stages import StageStopped, faults, get_kind
from stages.traits import TRAINS

from . import __version__
from .context import StopFlag, build_context, warn
from .data import Datasets, require_ground_truth
from .distributed import Announcer, Rendezvous
from .graph import stage_keys, topological_order
from .records import PipelineRecord, RunStatus, StageEntry, StageRecord, StageState
from .spec import PipelineSpec, SpecError, StageSpec
from .store import LockHeld, StageDir, Workspace, sha256_file

PARENT_TAG = "mlflow.parentRunId"  # MLflow's link from a child run to its parent
WORKSPACE_TAG = "orchestrator.workspace"  # on parent runs: the workspace's id (Workspace.identity)


class StageFailed(Exception):
    """A stage raised; the message says which and why, and how to continue."""


class Stopped(Exception):
    """SIGINT/SIGTERM: the running stage checkpointed and every run was closed as KILLED."""


@dataclass
class StagePlan:
    name: str
    kind: str
    upstream: str | None
    key: str | None
    state: StageState
    data: str
    record: StageRecord | None = None
    note: str = ""


def _flatten(prefix: str, value, out: dict[str, str]) -> dict[str, str]:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = json.dumps(value) if isinstance(value, list | tuple) else str(value)
    return out


def plan(spec: PipelineSpec, workspace: Workspace | None, datasets: Datasets, strict_data: bool) -> list[StagePlan]:
    """What running `spec` would do now. strict_data=False (for `plan`) tolerates absent real data; True also
    refuses a stage needing ground truth on real data without any (SpecError)."""
    identity = datasets.identity if strict_data else datasets.identity_or_none
    keys = stage_keys(spec, identity, __version__)
    if strict_data:
        require_ground_truth(spec, datasets)
        check_from_checkpoints(spec)
    previous = workspace.pipeline_record(spec.name, spec.seed) if workspace and workspace.exists else None
    mine = previous or PipelineRecord()
    out = []
    for name in topological_order(spec):
        st = spec.stages[name]
        key = keys[name]
        data = ", ".join(str(r) for r in st.data_refs()) or "-"
        p = StagePlan(name, st.kind, st.upstream, key, StageState.RUN, data)
        if key is None:
            p.state, p.note = StageState.UNKNOWN, "dataset not found here: key unknown"
        elif workspace is not None and workspace.exists:
            sd = workspace.stage(key)
            try:
                p.record = sd.record()
            except ValueError as exc:
                p.note = f"damaged record, will redo ({exc})"
            if p.record is not None:
                p.state = StageState.DONE if mine.done_here(name, key) else StageState.REUSE
                if p.state == StageState.REUSE:
                    p.note = f"from {p.record.origin}"
            elif sd.has_checkpoints():
                p.state = StageState.RESUME
        out.append(p)
    return out


def check_from_checkpoints(spec: PipelineSpec) -> None:
    """Every `from_checkpoint:` file is a model checkpoint of ours (loaded weights_only) holding the pipeline's
    network; SpecError at the place that names it otherwise."""
    for st in spec.stages.values():
        if st.from_checkpoint is None:
            continue
        from esnet.models import CheckpointLoadError, read_checkpoint

        try:
            ckpt = read_checkpoint(st.from_checkpoint)
        except CheckpointLoadError as exc:
            raise SpecError(
                st.checkpoint_at,
                f"stage '{st.name}': from_checkpoint {exc} (a file of the authors' code becomes one with "
                "`orchestrate import-weights --from-authors FILE --arch ARCH --out FILE.pt`)",
            ) from None
        held, model = (ckpt.get("arch"), ckpt.get("width")), (spec.model.arch, spec.model.width)
        if held != model:
            raise SpecError(
                st.checkpoint_at,
                f"stage '{st.name}': from_checkpoint {st.from_checkpoint} holds {held[0]} width {held[1]:g}, but the "
                f"pipeline's model is {model[0]} width {model[1]:g} (set `model:` to the file's network)",
            )


def _checkpoint_tags(st: StageSpec) -> dict[str, str]:
    if st.from_checkpoint is None:
        return {}
    return {"from_checkpoint": str(st.from_checkpoint), "from_checkpoint_sha256": st.checkpoint_sha256}


@dataclass
class Runner:
    workspace: Workspace
    make_tracker: Callable[[], object]  # created on first need: an up-to-date run never imports mlflow
    command: list[str]  # the command line to print when asking the user to continue
    wait: bool = False
    nproc: int = 1
    stop: StopFlag = field(default_factory=StopFlag)
    out: Callable[[str], None] = print
    executor: str = "local"  # or "ray"
    address: str | None = None  # the Ray cluster (None: start one on this machine)
    rdzv: Rendezvous = field(default_factory=Rendezvous)  # several machines for the local executor's DDP stages

    _tracker: object | None = None
    _ray: object | None = None  # the RayExecutor while `run` uses one
    _announcer: Announcer | None = None  # tells joined machines about DDP stages (rdzv.multinode)
    _claims: dict = field(default_factory=dict)
    _guard: threading.Lock = field(default_factory=threading.Lock)

    @property
    def tracker(self):
        with self._guard:
            if self._tracker is None:
                tracker = self.make_tracker()
                self._tracker = _Serialized(tracker) if self.executor == "ray" else tracker
        return self._tracker

    def run(self, specs: Iterable[PipelineSpec]) -> list[PipelineRecord]:
        specs = list(specs)
        summaries = []
        try:
            with _signals(self.stop):
                if self.rdzv.multinode:
                    self._announcer = Announcer(self.workspace, self.rdzv)
                    self._announcer.start()
                if self.executor == "ray":
                    return self._run_on_ray(specs)
                for spec in specs:
                    if self.stop.is_set():
                        raise Stopped(f"stopped before {spec.name}; continue with: {self.continue_hint()}")
                    summaries.append(self.run_pipeline(spec))
        finally:
            if self._announcer is not None:
                self._announcer.finish()
            if self._tracker is not None:
                self._tracker.close()
            if self._ray is not None:
                self._ray.stop()
                self._ray = None
        return summaries

    def _run_on_ray(self, specs: list[PipelineSpec]) -> list[PipelineRecord]:
        """Every pipeline in a thread of its own; the first failure is raised once all have ended."""
        from .ray_executor import RayExecutor

        self._ray = RayExecutor(self.address).start()
        for spec in specs:  # a stage no node can hold is refused before anything is created
            for st in spec.stages.values():
                self._ray.check_fits(f"stage {st.name} of {spec.name}", *self._ray_resources(st)[1:])
        with ThreadPoolExecutor(max_workers=max(1, len(specs)), thread_name_prefix="pipeline") as pool:
            futures = [pool.submit(self.run_pipeline, spec) for spec in specs]
            _wait_all(futures)
        _raise_first(futures, f"stopped; continue with: {self.continue_hint()}")
        return [f.result() for f in futures]

    def continue_hint(self) -> str:
        return shlex.join(self.command)

    # --------------------------------------------------------------------------------------------- one pipeline
    def run_pipeline(self, spec: PipelineSpec) -> PipelineRecord:
        ws = self.workspace
        datasets = Datasets(ws)
        label = f"{spec.name} (seed {spec.seed}, {spec.schedule})"
        lock = ws.pipeline_lock(spec.name, spec.seed)
        with lock.acquire(wait=self.wait, note={"pipeline": str(spec.path)}):
            if lock.stale:
                warn(f"{label}: taking over the lock left by dead process {lock.stale.get('pid')}")
            stages = plan(spec, ws, datasets, strict_data=True)
            try:
                previous = ws.read_pipeline_record(spec.name, spec.seed)
            except ValueError as exc:
                warn(f"{label}: {exc}; starting a new pipeline run (stages already done are reused, not retrained)")
                previous = None
            keys = {p.name: p.key for p in stages}
            if (
                previous is not None
                and previous.finished
                and previous.keys == keys
                and all(p.state == StageState.DONE for p in stages)
            ):
                self.out(f"{label}: up to date, nothing to run")
                return previous
            same = previous is not None and previous.keys == keys
            recorded = previous.parent_run_id if same and not previous.finished else None
            # A process killed between creating the parent run and recording it left that run RUNNING: adopt it.
            resume_parent = recorded or self._orphan_parent(spec, previous.parent_run_id if previous else None)
            from .tracking import source_tags  # the tracker imported MLflow already

            parent = self.tracker.start_pipeline_run(
                spec.experiment,
                f"{spec.name}-seed{spec.seed}",
                tags={
                    "pipeline": spec.name,
                    "schedule": spec.schedule,
                    "model": spec.model_label,
                    "seed": str(spec.seed),
                    "pipeline_file": str(spec.path),
                    WORKSPACE_TAG: ws.identity(),
                    **(source_tags(spec.path) if resume_parent is None else {}),  # git commit, source, user
                },  # fmt: skip
                params=_flatten("", {k: v for k, v in spec.resolved.items() if k != "stages"}, {}),
                resume_run_id=resume_parent,
            )
            if recorded is None:  # a new or adopted run (an adopted one may have died before this upload)
                import yaml

                self.tracker.log_text(parent, yaml.safe_dump(spec.resolved, sort_keys=False), "pipeline.resolved.yaml")
            kept = previous.stages.items() if previous is not None else ()
            record = PipelineRecord(
                pipeline=spec.name,
                path=str(spec.path),
                schedule=spec.schedule,
                model=spec.model.model_dump(mode="json"),
                seed=spec.seed,
                experiment=spec.experiment,
                parent_run_id=parent,
                status=RunStatus.RUNNING,
                keys=keys,
                stages={k: v for k, v in kept if v.key == keys.get(k)},
                started=previous.started if recorded else time.time(),
            )
            ws.write_pipeline_record(spec.name, spec.seed, record)
            self.out(f"{label}: {len(stages)} stages")
            status = RunStatus.FAILED
            box = [record]  # the record as stages finish (threads under the Ray executor)
            try:
                self._run_stages(spec, stages, datasets, parent, box, label)
                status = RunStatus.FINISHED
            except (Stopped, StageStopped):
                status = RunStatus.KILLED
                raise Stopped(f"{label}: stopped; continue with: {self.continue_hint()}") from None
            finally:
                done = box[0].stages  # in the plan's order, whichever thread finished first
                record = replace(box[0], stages={p.name: done[p.name] for p in stages if p.name in done})
                final = final_metrics(spec, record)
                record = replace(record, status=status, metrics=final)
                if status == RunStatus.FINISHED:
                    self.tracker.log_metrics(parent, final, 0)
                self.tracker.end_run(parent, status.value)
                self.tracker.flush()
                ws.write_pipeline_record(spec.name, spec.seed, record)
            return record

    def _run_stages(self, spec, stages: list[StagePlan], datasets, parent: str, box: list, label: str) -> None:
        """Run the planned stages, recording each as it ends in box[0] and the pipeline record. Locally one after
        another; under Ray each in a thread that starts once its upstream stage has ended."""
        guard = threading.Lock()
        prefix = f"{spec.name}/{spec.seed} " if self._ray is not None else ""

        def one(i: int, p: StagePlan, upstream: Future | None) -> None:
            if upstream is not None:
                upstream.result()  # its failure is this stage's: it is raised (once) for the upstream
            if self.stop.is_set():  # a signal during a stage that does not check it, or a hand-over
                raise Stopped(label)
            entry = self._run_stage(spec, p, datasets, parent, box[0], f"{prefix}[{i}/{len(stages)}]")
            with guard:
                box[0] = box[0].with_stage(p.name, entry)
                self.workspace.write_pipeline_record(spec.name, spec.seed, box[0])

        if self._ray is None:
            for i, p in enumerate(stages, 1):
                one(i, p, None)
            return
        futures: dict[str, Future] = {}
        with ThreadPoolExecutor(max_workers=len(stages), thread_name_prefix=f"{spec.name}-stage") as pool:
            for i, p in enumerate(stages, 1):
                futures[p.name] = pool.submit(one, i, p, futures.get(p.upstream))
            _wait_all(list(futures.values()))
        _raise_first(list(futures.values()), label)

    @contextmanager
    def _claim(self, key: str):
        """Under Ray, threads of this process needing the same stage take turns (the file lock would refuse or
        poll); the first runs it, the next finds it done and reuses it."""
        if self._ray is None:
            yield
            return
        with self._guard:
            claim = self._claims.setdefault(key, threading.Lock())
        with claim:
            yield

    # ------------------------------------------------------------------------------------------------ one stage
    def _run_stage(self, spec, p: StagePlan, datasets, parent: str, record: PipelineRecord, counter: str) -> StageEntry:
        with self._claim(p.key):
            return self._run_stage_claimed(spec, p, datasets, parent, record, counter)

    def _run_stage_claimed(self, spec, p, datasets, parent: str, record: PipelineRecord, counter: str) -> StageEntry:
        ws = self.workspace
        st = spec.stages[p.name]
        sd = ws.stage(p.key)
        sd.root.mkdir(parents=True, exist_ok=True)
        lock = sd.lock()
        try:
            lock.acquire(wait=self.wait, note={"pipeline": str(spec.path), "stage": p.name})
        except LockHeld as exc:
            raise LockHeld(f"stage {p.name}: {exc}") from None
        with lock:
            if lock.stale:
                warn(f"stage {p.name}: taking over the lock left by dead process {lock.stale.get('pid')}")
            done_here = record.done_here(p.name, p.key)
            try:
                done = sd.record(verify=not done_here)
            except ValueError as exc:
                start = "its newest checkpoint" if sd.has_checkpoints() else "the start (no checkpoint is left)"
                warn(f"stage {p.name}: {exc}; redoing the stage from {start}")
                sd.record_path.unlink(missing_ok=True)
                if not sd.has_checkpoints():  # the finished run belongs to the lost result: the redo gets its own
                    (sd.root / "run.json").unlink(missing_ok=True)
                done = None
            if done is not None and sd.checkpoints.is_dir() and any(sd.checkpoints.iterdir()):
                from stages.checkpoint import CheckpointStore

                CheckpointStore(sd.checkpoints).prune()  # a kill came between the record and the prune
            if done is not None and done_here:
                self.out(f"{counter} {p.name}: done (key {p.key}), skipped")
                return replace(record.stages[p.name], state=StageState.DONE, spent_s=0.0, saved_s=0.0)
            if done is not None and done.run_id and done.run_id == self._stage_run(parent, spec, p):
                # Done by this very pipeline run, which was killed before it recorded the hand-over.
                self.out(f"{counter} {p.name}: done (key {p.key}), finishing its hand-over")
                self.tracker.close_orphans([done.run_id], RunStatus.FINISHED.value)
                return StageEntry(p.key, StageState.RUN, done.run_id, done.metrics, spent_s=done.seconds, kind=p.kind)
            if done is not None:
                return self._reuse(spec, p, done, parent, counter, datasets)
            return self._execute(spec, st, p, sd, datasets, parent, record, counter)

    def _reuse(
        self, spec, p: StagePlan, done: StageRecord, parent: str, counter: str, datasets: Datasets
    ) -> StageEntry:
        self.out(f"{counter} {p.name}: reused (key {p.key}, from {done.origin})")
        run_id = self.tracker.start_stage_run(
            parent, spec.experiment, p.name,
            tags={"stage": p.name, "stage_key": p.key, "kind": p.kind, "reused_from": str(done.run_id),
                  "checkpoint_path": str(done.checkpoint_path or ""),
                  "checkpoint_sha256": str(done.sha256 or ""), **_checkpoint_tags(spec.stages[p.name])},
            params={},
            resume_run_id=self._stage_run(parent, spec, p, reused=True),  # one made before a kill: no second one
        )  # fmt: skip
        self.tracker.log_inputs(run_id, _dataset_inputs(spec, spec.stages[p.name], self.workspace, datasets))
        if done.metrics:
            self.tracker.log_metrics(run_id, done.metrics, 0)
        self.tracker.end_run(run_id, RunStatus.FINISHED.value)
        return StageEntry(p.key, StageState.REUSE, run_id, done.metrics, saved_s=done.seconds, kind=p.kind)

    def _execute(self, spec, st, p: StagePlan, sd: StageDir, datasets, parent, record, counter) -> StageEntry:
        resuming = sd.has_checkpoints()
        info = sd.run_info()
        # Built (and the checkpoint it starts from checked) before the stage's MLflow run exists: a refused start
        # leaves no run behind. The run's id is set once the run is made.
        ctx = build_context(
            spec, p.name, self.workspace, datasets, record.keys, tracker=self.tracker, run_id=None, stop=self.stop
        )
        run_id = self.tracker.start_stage_run(
            parent, spec.experiment, p.name,
            tags={"stage": p.name, "stage_key": p.key, "kind": p.kind, "pipeline": spec.name,
                  **_checkpoint_tags(st)},
            params=_flatten("", st.config.model_dump(mode="json"), {}),
            # run.json is written just after the run is created: a kill in between leaves the run to find by tags
            resume_run_id=info.get("run_id") or self._stage_run(parent, spec, p),
        )  # fmt: skip
        sd.write_run_info({"run_id": run_id, "pipeline": spec.name, "stage": p.name})
        self.tracker.log_inputs(run_id, _dataset_inputs(spec, st, self.workspace, datasets))
        self.out(f"{counter} {p.name}: {'resuming' if resuming else 'running'} {p.kind} (key {p.key})")
        ctx.run_id = run_id
        kind = get_kind(st.kind)
        started = time.perf_counter()
        here = self._ray is None  # a Ray task samples the machine it runs on
        sampler = self.tracker.system_metrics(run_id) if st.config.runtime.system_metrics and here else None
        try:
            if self._ray is not None:
                result = self._on_ray(spec, st, p, run_id, record.keys)
            elif (self.nproc > 1 or self.rdzv.multinode) and kind.trains:
                result = self._distributed(spec, p, run_id, record.keys)
            else:
                result = kind.run(ctx)
        except StageStopped:
            self.tracker.end_run(run_id, RunStatus.KILLED.value)
            raise
        except Exception as exc:
            self.tracker.end_run(run_id, RunStatus.FAILED.value)
            where = f"stage {p.name} ({p.kind}) failed: {type(exc).__name__}: {exc}"
            hint = f"fix it, then `{self.continue_hint()}` continues from the last checkpoint"
            raise StageFailed(f"{where}; {hint}") from exc
        finally:
            if sampler is not None:
                sampler.stop()
        wall = getattr(result, "wall_s", None) or time.perf_counter() - started  # a worker's: not Ray's queue too
        for art in result.artifacts:
            self.tracker.log_artifact(run_id, art, "visualizations")
        sha = sha256_file(result.checkpoint) if result.checkpoint else None
        done = StageRecord(
            key=p.key, kind=p.kind, stage=p.name, pipeline=spec.name, run_id=run_id,
            checkpoint=result.checkpoint.name if result.checkpoint else None,
            checkpoint_path=str(result.checkpoint) if result.checkpoint else None, sha256=sha,
            size=result.checkpoint.stat().st_size if result.checkpoint else None,
            metrics=result.metrics, seconds=result.seconds, version=__version__, finished=time.time(),
        )  # fmt: skip
        if sha:
            self.tracker.set_tags(run_id, {"checkpoint_path": str(result.checkpoint), "checkpoint_sha256": sha})
            if spec.tracking.log_models:  # uploaded from the stage folder (final.pt stays there for a replay)
                self.tracker.log_artifact(run_id, result.checkpoint, "checkpoints")
        self.tracker.log_metrics(run_id, {f"final/{k}": v for k, v in result.metrics.items()}, 0)
        self.tracker.flush()  # a kill after the record must not lose them: the stage is not executed again
        sd.write_record(done)  # the stage is done from here on
        faults.point("handover")
        self.tracker.end_run(run_id, RunStatus.FINISHED.value)
        ctx.checkpoints.prune()
        return StageEntry(
            p.key, StageState.RESUME if resuming else StageState.RUN, run_id, result.metrics, spent_s=wall, kind=p.kind
        )

    def _stage_run(self, parent: str, spec: PipelineSpec, p: StagePlan, reused: bool = False) -> str | None:
        """The id of a run already made for this stage under `parent` (reused or not), if MLflow can tell."""
        runs = self.tracker.find_runs(spec.experiment, tags={PARENT_TAG: parent, "stage": p.name, "stage_key": p.key})
        runs = [r for r in runs if ("reused_from" in r.tags) == reused]
        return runs[0].run_id if runs else None

    def _orphan_parent(self, spec: PipelineSpec, known: str | None) -> str | None:
        """A RUNNING parent run of this pipeline, seed and workspace that no record names: its process died right
        after creating it. We hold the pipeline lock, so no live process owns it. Returns the newest such run and
        closes the others (and `known`, the recorded one that is not continued) as KILLED."""
        tags = {"pipeline": spec.name, "seed": str(spec.seed), WORKSPACE_TAG: self.workspace.identity()}
        runs = self.tracker.find_runs(spec.experiment, tags=tags, status="RUNNING")
        orphans = [r.run_id for r in runs if PARENT_TAG not in r.tags and "stage" not in r.tags and r.run_id != known]
        stale = orphans[1:] + ([known] if known else [])
        for run_id in stale:  # with their stage runs a kill left RUNNING (a continued stage is set RUNNING again)
            children = self.tracker.find_runs(spec.experiment, tags={PARENT_TAG: run_id}, status="RUNNING")
            self.tracker.close_orphans([run_id, *(r.run_id for r in children)], "KILLED")
        return orphans[0] if orphans else None

    def _ray_resources(self, st: StageSpec) -> tuple[int, int, int]:
        """(ranks, CPUs per rank, GPUs per rank) of a stage under Ray."""
        runtime = st.config.runtime
        ranks = self.nproc if st.kind in TRAINS else 1
        return ranks, runtime.threads or 1, 1 if self._ray.uses_gpu(runtime.device) else 0

    def _job(self, spec: PipelineSpec, p: StagePlan, run_id: str, keys: dict[str, str | None]):
        """The stage's job file for a process elsewhere (torchrun ranks, a Ray task), which logs into the stage's
        run: it must exist in the store first."""
        from .worker import write_job

        job = write_job(self.workspace, spec, p.name, keys, run_id, tracking_uri=self.tracker.uri)
        self.tracker.flush()
        return job

    def _on_ray(self, spec: PipelineSpec, st: StageSpec, p: StagePlan, run_id: str, keys: dict[str, str | None]):
        ranks, cpus, gpus = self._ray_resources(st)
        return self._ray.run_stage(self._job(spec, p, run_id, keys), ranks=ranks, cpus=cpus, gpus=gpus,
                                   stop=self.stop, label=f"stage {p.name}")  # fmt: skip

    def _distributed(self, spec: PipelineSpec, p: StagePlan, run_id: str, keys: dict[str, str | None]):
        """Run a training stage under torchrun: `nproc` processes here, on `rdzv.nnodes` machines."""
        from .distributed import run_stage

        job = self._job(spec, p, run_id, keys)
        return run_stage(job, p.key, self.nproc, self.rdzv, self._announcer, self.stop, f"stage {p.name}")


_CONTEXT = {"data": "training", "val": "validation"}  # MLflow's mlflow.data.context values


def _dataset_inputs(spec: PipelineSpec, st: StageSpec, workspace: Workspace, datasets: Datasets) -> list[dict]:
    """The stage's datasets as MLflow inputs: `name:split`, the fingerprint of its stage key as digest, the root
    (a synthetic world's folder in the workspace) as source. Tracking must not fail a stage: [] on any error."""
    out = []
    try:
        for field_name, ds, split in spec.stage_datasets(st):
            identity = datasets.identity(ds, split)
            root = workspace.synthetic_root(identity) if ds.synthetic is not None else ds.root
            context = "evaluation" if not st.trains and field_name == "data" else _CONTEXT[field_name]
            out.append({
                "name": f"{ds.name}:{split}", "digest": identity, "source": str(root), "context": context,
                "profile": {"kind": ds.kind, "split": split, "options": dict(ds.options),
                            "synthetic": ds.synthetic is not None},
                "tags": {"split": split, "kind": ds.kind},
            })  # fmt: skip
    except Exception as exc:  # noqa: BLE001
        warn(f"stage {st.name}: its datasets are not recorded as MLflow inputs ({exc})")
        return []
    return out


def final_metrics(spec: PipelineSpec, record: PipelineRecord) -> dict[str, float]:
    """Metrics copied onto the parent run: each evaluate stage's (`eval/<m>` when there is one, else
    `<stage>/<m>`), compute spent and saved by reuse."""
    stages = record.stages
    evals = [n for n in topological_order(spec) if spec.stages[n].kind == "evaluate" and n in stages]
    out: dict[str, float] = {}
    for n in evals:
        prefix = "eval" if len(evals) == 1 else n
        for k, v in stages[n].metrics.items():
            out[f"{prefix}/{k}"] = float(v)
    out["compute_s"] = sum(float(s.spent_s) for s in stages.values())
    out["saved_by_reuse_s"] = sum(float(s.saved_s) for s in stages.values())
    return out


class _Serialized:
    """The tracker shared by the runner's threads under the Ray executor: one call at a time."""

    def __init__(self, tracker) -> None:
        self._tracker = tracker
        self._lock = threading.RLock()

    def __getattr__(self, name: str):
        attr = getattr(self._tracker, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            with self._lock:
                return attr(*args, **kwargs)

        return call


def _wait_all(futures: list[Future]) -> None:
    """Wait in short steps: the main thread must stay free to take SIGINT/SIGTERM."""
    while not all(f.done() for f in futures):
        time.sleep(0.2)


def _raise_first(futures: list[Future], stopped: str) -> None:
    """Re-raise the first failure in submission order; a stop anywhere is one Stopped."""
    errors = [f.exception() for f in futures if f.exception() is not None]
    if any(isinstance(e, Stopped | StageStopped) for e in errors):
        raise Stopped(stopped)
    if errors:
        raise errors[0]


class _signals:
    """First SIGINT/SIGTERM: ask the running stage to checkpoint and stop. Second: stop at once."""

    def __init__(self, stop: StopFlag) -> None:
        self.stop = stop
        self.previous = {}

    def __enter__(self):
        def handler(signum, frame):
            if self.stop.is_set():
                raise KeyboardInterrupt
            self.stop.set(signum)
            print(f"\n{signal.Signals(signum).name}: checkpointing and stopping (again to abort)", file=sys.stderr)

        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, handler)
        return self

    def __exit__(self, *exc):
        for sig, h in self.previous.items():
            signal.signal(sig, h)
