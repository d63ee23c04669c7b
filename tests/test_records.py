"""The workspace's typed records (orchestrator.records) read what the code before them wrote, byte for byte, and
the DDP worker's context checks the checkpoint it starts from as the runner's does."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from orchestrator.records import PipelineRecord, RunStatus, StageEntry, StageRecord, StageState

ROOT = Path(__file__).resolve().parents[1]
SMOKE_SF_K = ROOT / "pipelines" / "smoke" / "sf_k.yaml"

# Written by the store before the typed records (json.dumps(indent=2, sort_keys=True) + newline).
STAGE_RECORD = """{
  "checkpoint": "final.pt",
  "checkpoint_path": "/ws/stages/ab12/final.pt",
  "finished": 1714000000.5,
  "key": "ab12",
  "kind": "train",
  "metrics": {
    "steps": 10.0,
    "val_epe": 3.25
  },
  "pipeline": "smoke_sf_k",
  "run_id": "r1",
  "seconds": 12.5,
  "sha256": "00ff",
  "size": 1234,
  "stage": "sf",
  "version": "0.1.0"
}
"""
PIPELINE_RECORD = """{
  "experiment": "esnet",
  "keys": {
    "k": "cd34",
    "sf": "ab12"
  },
  "metrics": {
    "compute_s": 12.5,
    "saved_by_reuse_s": 3.0
  },
  "model": {
    "arch": "esnet",
    "width": 0.0625
  },
  "parent_run_id": "p1",
  "path": "pipelines/smoke/sf_k.yaml",
  "pipeline": "smoke_sf_k",
  "schedule": "SF+K",
  "seed": 0,
  "stages": {
    "k": {
      "key": "cd34",
      "kind": "finetune",
      "metrics": {},
      "run_id": "r2",
      "saved_s": 3.0,
      "spent_s": 0.0,
      "state": "reuse"
    },
    "sf": {
      "key": "ab12",
      "kind": "train",
      "metrics": {
        "val_epe": 3.25
      },
      "run_id": "r1",
      "saved_s": 0.0,
      "spent_s": 12.5,
      "state": "run"
    }
  },
  "started": 1714000000.0,
  "status": "FINISHED"
}
"""


def _dump(payload) -> str:
    return json.dumps(payload, indent=2, sort_keys=True) + "\n"


def test_records_in_todays_format_read_and_write_the_same_bytes():
    stage = StageRecord.from_json(json.loads(STAGE_RECORD))
    assert stage.sha256 == "00ff" and stage.size == 1234 and stage.origin == "smoke_sf_k:sf"
    assert _dump(stage.to_json()) == STAGE_RECORD
    record = PipelineRecord.from_json(json.loads(PIPELINE_RECORD))
    assert record.finished and record.status is RunStatus.FINISHED
    assert record.stages["k"].state is StageState.REUSE and record.done_here("sf", "ab12")
    assert not record.done_here("sf", "other")
    assert _dump(record.to_json()) == PIPELINE_RECORD
    running = json.loads(PIPELINE_RECORD)
    del running["metrics"]  # a run that has not ended yet has no metrics: none are written either
    running["status"] = "RUNNING"
    assert _dump(PipelineRecord.from_json(running).to_json()) == _dump(running)


def test_a_workspace_written_before_the_types_still_reads(tmp_path):
    from orchestrator.store import Workspace

    ws = Workspace(tmp_path / "ws").create()
    sd = ws.stage("ab12")
    sd.root.mkdir(parents=True)
    (sd.root / "final.pt").write_bytes(b"x" * 1234)
    sd.record_path.write_text(STAGE_RECORD)
    assert sd.record() == StageRecord.from_json(json.loads(STAGE_RECORD))
    with pytest.raises(ValueError, match="does not match the sha256"):
        sd.record(verify=True)
    path = ws.pipeline_record_path("smoke_sf_k", 0)
    path.parent.mkdir(parents=True)
    path.write_text(PIPELINE_RECORD)
    assert ws.pipeline_record("smoke_sf_k", 0).keys == {"k": "cd34", "sf": "ab12"}
    ws.write_pipeline_record("smoke_sf_k", 0, ws.pipeline_record("smoke_sf_k", 0))
    assert path.read_text() == PIPELINE_RECORD
    # A minimal record (as test_compare writes) reads with defaults; one that is not a record is damaged.
    ws.write_pipeline_record("m", 1, PipelineRecord(seed=1, status=RunStatus.FINISHED, metrics={"eval/epe": 1.0}))
    assert [r.metrics for r in ws.pipeline_records("m")] == [{"eval/epe": 1.0}]
    path.write_text('{"stages": [1]}')
    with pytest.raises(ValueError, match="seed-0.json is damaged"):
        ws.read_pipeline_record("smoke_sf_k", 0)
    assert ws.pipeline_record("smoke_sf_k", 0) is None
    sd.record_path.write_text('{"key": "ab12"}')
    with pytest.raises(ValueError, match="record.json is damaged \\(missing fields\\)"):
        sd.record()


def test_stage_state_values_are_the_strings_on_disk():
    assert [s.value for s in StageState] == ["done", "reuse", "resume", "run", "unknown"]
    entry = StageEntry.from_json({"key": "k", "state": "resume"})
    assert entry.state is StageState.RESUME and entry.to_json()["state"] == "resume"
    with pytest.raises(ValueError):
        StageEntry.from_json({"key": "k", "state": "exploded"})


def _upstream_done(ws, key: str) -> Path:
    from stages.base import FINAL_CHECKPOINT

    sd = ws.stage(key)
    sd.root.mkdir(parents=True)
    final = sd.root / FINAL_CHECKPOINT
    final.write_bytes(b"weights" * 10)
    from orchestrator.store import sha256_file

    sd.write_record(StageRecord(key=key, metrics={}, checkpoint=final.name, sha256=sha256_file(final), size=70))
    return final


@pytest.mark.parametrize("path", ["runner", "worker"])
def test_a_tampered_upstream_checkpoint_is_refused_by_either_context_builder(tmp_path, path):
    """The runner's build_context and the DDP worker's job_context check the upstream final.pt against the
    sha256 in its record (the worker used to take the file as it was)."""
    from orchestrator.context import StopFlag, build_context
    from orchestrator.data import Datasets
    from orchestrator.spec import load_pipeline
    from orchestrator.store import Workspace
    from orchestrator.worker import job_context, write_job

    ws = Workspace(tmp_path / "ws").create()
    spec = load_pipeline(SMOKE_SF_K)
    keys = {"sf": "up", "k": "down", "k_val": "ev"}
    final = _upstream_done(ws, "up")
    ws.stage("down").root.mkdir(parents=True)

    def context():
        if path == "runner":
            return build_context(spec, "k", ws, Datasets(ws), keys, tracker=None, run_id="r", stop=StopFlag())
        job = json.loads(write_job(ws, spec, "k", keys, "r").read_text())
        return job_context(job, tracker=None, stop=StopFlag(), rank=1, world_size=2)

    ctx = context()
    assert ctx.upstream == final and ctx.work_dir == ws.stage("down").root
    assert ctx.final == ws.stage("down").root / "final.pt"
    final.write_bytes(b"WEIGHTS" * 10)  # the same size: only the sha256 tells
    with pytest.raises(ValueError, match="does not match the sha256"):
        context()
    final.unlink()
    ws.stage("up").record_path.unlink()
    with pytest.raises(ValueError, match="has no done record"):
        context()
