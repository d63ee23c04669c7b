"""Configs of the stage kinds (one model per kind). Defaults follow the paper (DESIGN section 5)."""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from .config import Crop, DataRef, LRRule, Round, StageConfig, Strict, _data_ref
from .schedule import FINETUNE_PRESET_FIELDS, PRESET_FIELDS, PRESETS, preset_lr, preset_rounds
from .traits import STAGE_KINDS

Ref = Annotated[DataRef, Field(description="`name` or `name:split` of a pipeline dataset")]


class _DataFields(StageConfig):
    data: DataRef
    val: DataRef | None = None
    val_pairs: Annotated[int, Field(gt=0)] | None = None  # cap on validation pairs (all by default)

    @field_validator("data", "val", mode="before")
    @classmethod
    def _ref(cls, v):
        return None if v is None else _data_ref(v)


class _Optimisation(_DataFields):
    batch_size: Annotated[int, Field(gt=0, le=4096)] = 4
    crop: Crop = (256, 512)
    kitti_crop_rule: bool | None = None  # None: on for kitti2015 data (y in [H/4, H - h])
    # Lowest top row of a crop (the authors' DrivingStereo loader: 120); clamped to H - h on short images.
    crop_top: Annotated[int, Field(ge=0, le=100_000)] = 0
    # The authors' (utils/preprocess.py): every pair's views are darkened, desaturated and flattened towards grey
    # by factors in [1 - jitter, 1], in random order, then PCA lighting noise (sigma `lighting`), each view drawn
    # on its own. `symmetric`: factors in [1 - jitter, 1 + jitter], fixed order, clipped, no lighting (ours).
    # `jitter: 0` turns colour augmentation off altogether.
    jitter: Annotated[float, Field(ge=0, le=1)] = 0.4
    # Ours: zoom each training pair by a log-uniform factor in [lo, hi] before the crop, disparities scaled with it
    # (esnet.data.random_scaled_crop), so the network sees disparities beyond its dataset's range. Unset: no zoom,
    # and the stage's key is what it was before the field existed.
    scale: tuple[Annotated[float, Field(gt=0, le=8)], Annotated[float, Field(gt=0, le=8)]] | None = None
    jitter_style: Literal["authors", "symmetric"] = "authors"
    lighting: Annotated[float, Field(ge=0, le=1)] = 0.1
    # The authors' loaders keep an epoch's last partial batch (DataLoader's default).
    drop_last: bool = False
    on_bad_sample: Literal["error", "skip"] = "error"
    # bf16 autocast; auto: bf16 where the device runs it natively (stages.runtime.fast_bf16), else fp32. The key
    # holds the word, not the outcome: a workspace shared by machines of both kinds reuses across them.
    amp: Literal["off", "bf16", "auto"] = "off"
    # The authors': Adam (0.9, 0.999) with amsgrad, no weight decay, no clipping (KITTI fine-tuning: no amsgrad).
    optimizer: Literal["adam", "adamw"] = "adam"
    amsgrad: bool = True
    weight_decay: Annotated[float, Field(ge=0, le=1)] = 0.0
    clip_grad_norm: Annotated[float, Field(gt=0)] | None = None
    # The authors build one Adam for all rounds: its moments carry over, the LR restarts with each round's rule.
    # `restart`: a fresh optimiser per round.
    optimizer_state: Literal["carry", "restart"] = "carry"
    # The authors' encoder sees the left and the right view in separate passes, so BatchNorm normalises each view
    # by its own statistics in training; `joint`: one pass over both (a batch of 2B; ours, a little faster).
    view_batchnorm: Literal["per_view", "joint"] = "per_view"
    # The model handed on: the final weights, or those of the best validation (`val` needed; the authors keep
    # `model_best` by EPE, and by the 3-px error on KITTI). `select_metric` unset: d1_all on kitti2015, else epe.
    select: Literal["final", "best_val"] = "final"
    select_metric: Literal["epe", "d1_all", "bad2"] | None = None
    # Ours: after the last round, BatchNorm statistics averaged over this many batches (0 = the running averages).
    bn_recalibrate: Annotated[int, Field(ge=0, le=100_000)] = 0
    # Ours: `frozen` keeps every BatchNorm on its running statistics while the weights train (for adapting a
    # trained network with small batches, where per-batch statistics are noise); `train` is the authors'.
    batchnorm: Literal["train", "frozen"] = "train"
    # Ours (schedule search, a budget): end the stage after this global iteration. The LR schedule and everything
    # else follow the full declared length, so the stage run to `stop_at` is a bitwise prefix of the longer one;
    # its training state at `stop_at` stays beside final.pt (stages.base.STOP_STATE) for a longer budget to
    # continue. Unset, it leaves the stage's key as it was before the field existed.
    stop_at: Annotated[int, Field(ge=1, le=100_000_000)] | None = None

    @model_validator(mode="after")
    def _best_needs_val(self):
        if self.select == "best_val" and self.val is None:
            raise ValueError("`select: best_val` needs a `val:` dataset to choose by (or `select: final`)")
        return self

    @field_validator("scale")
    @classmethod
    def _scale_range(cls, scale):
        if scale is not None and scale[0] > scale[1]:
            raise ValueError(f"scale {list(scale)} must be [low, high] with low <= high, e.g. [0.8, 1.6]")
        return scale

    @field_validator("crop")
    @classmethod
    def _crop_multiple(cls, crop: tuple[int, int]) -> tuple[int, int]:
        if crop[0] % 64 or crop[1] % 64:
            raise ValueError(f"crop {list(crop)} must be multiples of 64 (the network's stride), e.g. [256, 512]")
        return crop

    def key_fields(self) -> dict:
        out = super().key_fields()
        for name in ("stop_at", "scale"):  # unset, the keys stay what they were before these fields existed
            if getattr(self, name) is None:
                del out[name]
        return out

    def total_iterations(self) -> int | None:
        """The stage's length in iterations when its config alone tells (rounds counted in iterations); None when
        a round counts epochs (the length then depends on the data)."""
        return None


class TrainConfig(_Optimisation):
    """Supervised multi-round training: `preset` (optionally bounded by `iterations_per_round`) or `rounds`."""

    preset: Literal[tuple(PRESETS)] | None = None  # noqa: F821 - the names of stages.schedule.PRESETS
    rounds: list[Round] | None = None
    iterations_per_round: Annotated[int, Field(gt=0)] | None = None
    lr: Annotated[float, Field(gt=0, le=1)] | None = None
    # ESNet-M only, ours (the paper gives the mask no loss): weight of a BCE between its visibility masks and the
    # true visibility (the data's occlusion maps, else derived from dense ground truth).
    mask_loss: Annotated[float, Field(ge=0)] = 0.0
    # With `mask_loss`: the occluded and the visible pixels each weigh half of that BCE (esnet.losses.mask_loss).
    mask_balance: bool = False
    # Per preset, what this stage kind brings on top of PRESET_FIELDS (a stage's own values still win).
    kind_preset_fields: ClassVar[dict[str, dict]] = {}

    @model_validator(mode="before")
    @classmethod
    def _preset_fields(cls, data):
        if isinstance(data, dict) and data.get("preset") in PRESET_FIELDS:
            data = {**PRESET_FIELDS[data["preset"]], **cls.kind_preset_fields.get(data["preset"], {}), **data}
            if data["preset"] == "kitti" and data.get("val") is not None and "select" not in data:
                data["select"] = "best_val"  # kitti_finetune.py hands on best.tar, the best validation epoch
        return data

    @model_validator(mode="after")
    def _schedule(self) -> TrainConfig:
        if (self.preset is None) == (self.rounds is None):
            raise ValueError(f"give exactly one of `preset` ({', '.join(PRESETS)}) or explicit `rounds`")
        if self.rounds is not None and not self.rounds:
            raise ValueError("`rounds` is empty: give at least one round")
        if self.rounds is not None and self.iterations_per_round is not None:
            raise ValueError("`iterations_per_round` bounds a preset's rounds; with `rounds`, set `iterations` there")
        return self

    def key_fields(self) -> dict:
        out = super().key_fields()
        if not self.mask_balance:  # off, the keys stay what they were before the field existed
            del out["mask_balance"]
        if self.preset is not None:  # what the preset resolves to: a change to a preset moves its stages' keys
            out["schedule"] = {"rounds": [r.model_dump(mode="json") for r in self.resolved_rounds()],
                               "lr": self.resolved_lr()}  # fmt: skip
            # A value the preset gives anyway is the same training as leaving it out, so the same key (and reuse).
            if self.lr == preset_lr(self.preset):
                out["lr"] = None
            if self.iterations_per_round is not None and self.resolved_rounds() == preset_rounds(self.preset):
                out["iterations_per_round"] = None
        return out

    def resolved_rounds(self) -> list[Round]:
        if self.rounds is not None:
            return list(self.rounds)
        return preset_rounds(self.preset, self.iterations_per_round)

    def total_iterations(self) -> int | None:
        rounds = self.resolved_rounds()
        return sum(r.iterations for r in rounds) if all(r.iterations is not None for r in rounds) else None

    def resolved_lr(self) -> float:
        if self.lr is not None:
            return self.lr
        return preset_lr(self.preset) if self.preset else 1e-4


class FinetuneConfig(TrainConfig):
    """`train` with the KITTI preset by default."""

    kind_preset_fields = FINETUNE_PRESET_FIELDS

    @model_validator(mode="before")
    @classmethod
    def _default_preset(cls, data):
        if isinstance(data, dict) and "preset" not in data and "rounds" not in data:
            data = {**data, "preset": "kitti"}
        return data


class UnsupervisedLoss(Strict):
    """Mirror of esnet.losses.UnsupervisedLossConfig (paper defaults; MonoDepth2 where the paper is silent)."""

    alpha: Annotated[float, Field(ge=0, le=1)] = 0.85
    lambda_pe: Annotated[float, Field(ge=0)] = 5.0
    lambda_sm: Annotated[float, Field(ge=0)] = 0.1
    scales: Annotated[int, Field(ge=1, le=7)] = 4
    ssim_window: Annotated[int, Field(ge=3, le=11)] = 3
    upsample_to_full: bool = True
    normalize_disparity: bool = True
    smooth_scale_weighting: bool = False
    padding: Literal["border", "zeros"] = "border"


class SGBMConfig(Strict):
    """OpenCV StereoSGBM (MODE_HH) parameters of `method: sgbm`; defaults: esnet.classical's reference.
    `p1`/`p2` unset: 8 * 3 * block_size**2 and 32 * 3 * block_size**2."""

    num_disparities: Annotated[int, Field(ge=16, le=1024, multiple_of=16)] = 128
    block_size: Annotated[int, Field(ge=1, le=31)] = 3
    p1: Annotated[int, Field(ge=0)] | None = None
    p2: Annotated[int, Field(gt=0)] | None = None
    min_disparity: Annotated[int, Field(ge=0, le=1024)] = 0
    uniqueness_ratio: Annotated[int, Field(ge=0, le=100)] = 10
    speckle_window_size: Annotated[int, Field(ge=0)] = 100
    speckle_range: Annotated[int, Field(ge=0)] = 32
    disp12_max_diff: int = 1
    pre_filter_cap: Annotated[int, Field(ge=1, le=63)] = 63

    @model_validator(mode="after")
    def _valid(self) -> SGBMConfig:
        if self.block_size % 2 == 0:
            raise ValueError(f"block_size {self.block_size} must be odd, e.g. 3")
        area = 3 * self.block_size**2
        p1, p2 = self.p1 if self.p1 is not None else 8 * area, self.p2 if self.p2 is not None else 32 * area
        if p1 >= p2:
            raise ValueError(f"SGBM needs p1 < p2, got p1={p1}, p2={p2}")
        return self

    def params(self):
        """As esnet.classical.SGBMParams (imported here: OpenCV loads only when SGBM runs)."""
        from esnet.classical import SGBMParams

        return SGBMParams(**self.model_dump())


class PretrainConfig(_Optimisation):
    """Unsupervised photometric pre-training: needs no ground truth (`val`, if given, reports EPE)."""

    epochs: Annotated[int, Field(gt=0, le=100_000)] | None = None
    iterations: Annotated[int, Field(gt=0, le=100_000_000)] | None = None
    lr: Annotated[float, Field(gt=0, le=1)] = 1e-4
    lr_rule: LRRule = LRRule()
    loss: UnsupervisedLoss = UnsupervisedLoss()
    # Ours: weight of a multi-scale smooth L1 (stages.kinds.PROXY_WEIGHTS) towards StereoSGBM's confident matches on
    # the same unlabeled images (`proxy_sgbm` its parameters); 0 = photometric only (the paper's). No ground truth.
    proxy_loss: Annotated[float, Field(ge=0)] = 0.0
    proxy_sgbm: SGBMConfig = SGBMConfig()

    @model_validator(mode="before")
    @classmethod
    def _default_length(cls, data):
        if isinstance(data, dict) and data.get("epochs") is None and data.get("iterations") is None:
            data = {**data, "epochs": 30}  # the paper's 30 epochs
        return data

    @model_validator(mode="after")
    def _one_length(self) -> PretrainConfig:
        if self.epochs is not None and self.iterations is not None:
            raise ValueError("give one of `epochs` or `iterations`, not both")
        return self

    def total_iterations(self) -> int | None:
        return self.iterations

    def key_fields(self) -> dict:
        out = super().key_fields()
        if self.proxy_loss == 0:  # photometric only: the keys stay what they were before proxies existed
            del out["proxy_loss"], out["proxy_sgbm"]
        else:  # the checkpoint's training range grows with the proxies' since session 19: another checkpoint
            out["range"] = "proxies"
        return out

    def as_round(self) -> Round:
        """Pre-training as a single round (weights unused by the photometric loss)."""
        return Round(
            weights=[1, 1, 1, 1, 0, 0, 0], epochs=self.epochs, iterations=self.iterations, lr_rule=self.lr_rule
        )


class EvaluateConfig(_DataFields):
    """DisparityMetrics over a dataset split, plus a few visualisations. `method: network` (default) scores the
    stage's network (from its `from:` stage's weights, or untrained without one); `method: sgbm` scores OpenCV's
    StereoSGBM instead (no `from:`, no model)."""

    max_pairs: Annotated[int, Field(gt=0)] | None = None
    visualize: Annotated[int, Field(ge=0, le=100)] = 4
    method: Literal["network", "sgbm"] = "network"
    sgbm: SGBMConfig = SGBMConfig()
    # `devkit` (default): KITTI devkit metrics at the image's own size, counts pooled over all pairs (esnet.metrics).
    # `authors`: the authors' code's protocol, to compare with the paper's numbers like for like (esnet.protocols,
    # docs/protocols.md): EPE over 0 < gt < 192, Scene Flow / DrivingStereo resized to multiples of 64 and back
    # (disparity x width ratio), KITTI padded with black at the top/left, D1 >= 3 px and >= 5 %, values averaged
    # per batch (4 pairs; 8 on KITTI). For sceneflow, drivingstereo and kitti2015 data only.
    protocol: Literal["devkit", "authors"] = "devkit"
    # The network sees the views resized by this factor, its prediction is brought back to the pair's size (and
    # scored there). `auto`, per pair: the factor that brings the pair's disparities to the training range the
    # checkpoint records (esnet.models.auto_scale), for a camera unlike the training one's.
    scale: Annotated[float, Field(gt=0, le=4)] | Literal["auto"] = 1.0
    # Ours: the prediction through a weighted median guided by the left view's colours (esnet.refine), over a
    # (2 refine + 1)^2 window in px of the views the network saw; it sharpens blurred outlines. 0: off.
    refine: Annotated[int, Field(ge=0, le=64)] = 0
    # Ours: before the median, each pixel matched within `match` px of the prediction by the views' normalised
    # cross-correlation (esnet.refine.local_match), in px of the views the network saw; it corrects the network's
    # 1-3 px errors inside textured surfaces. 0: off.
    match: Annotated[int, Field(ge=0, le=32)] = 0
    # Ours: match and median this many times in all, each pass on the last one's result (docs/benchmarks.md,
    # "Session 18").
    passes: Annotated[int, Field(ge=1, le=4)] = 1
    # Ours: before all that, semi-global matching of the views around the prediction; a pixel without a reliable
    # match takes the nearest one to its left (esnet.sgm; docs/benchmarks.md "Session 19").
    sgm: bool = False

    @model_validator(mode="after")
    def _sgbm_only_for_sgbm(self) -> EvaluateConfig:
        if self.method != "sgbm" and "sgbm" in self.model_fields_set:
            raise ValueError("`sgbm` parameters apply to `method: sgbm` only (add it, or remove `sgbm:`)")
        if self.scale != 1.0 and (self.method == "sgbm" or self.protocol == "authors"):
            raise ValueError("`scale` applies to a network under the devkit protocol only (remove it)")
        if self.passes > 1 and not (self.refine or self.match):
            raise ValueError("`passes` repeats the refinement: give `refine` or `match` too (or remove `passes`)")
        return self

    @property
    def uses_network(self) -> bool:
        return self.method == "network"

    def key_fields(self) -> dict:
        out = super().key_fields()
        if self.method == "network":  # the keys of network evaluations stay what they were before `method`
            del out["method"], out["sgbm"]
        if self.protocol == "devkit":  # and those of devkit evaluations what they were before `protocol`
            del out["protocol"]
        if self.scale == 1.0:  # and those at the native size what they were before `scale`
            del out["scale"]
        elif self.scale == "auto":  # a changed rule for `auto` is another prediction (session 19: 1.0 -> 0.65)
            from esnet.models.inference import AUTO_TARGET  # here: configs load without torch (`orchestrate --help`)

            out["auto_target"] = AUTO_TARGET
        if not self.refine:  # and those unrefined what they were before `refine`
            del out["refine"]
        if not self.match:  # and those unmatched what they were before `match`
            del out["match"]
        if self.passes == 1:  # and those of one pass what they were before `passes`
            del out["passes"]
        if not self.sgm:  # and those without semi-global matching what they were before `sgm`
            del out["sgm"]
        return out


class BenchmarkConfig(StageConfig):
    """Inference time, FLOPs and peak memory of the stage's model."""

    size: tuple[int, int, int, int] = (1, 3, 576, 960)
    repeats: Annotated[int, Field(gt=0, le=1000)] = 5
    warmup: Annotated[int, Field(ge=0, le=100)] = 2
    dtype: Literal["fp32", "bf16"] = "fp32"

    @field_validator("size")
    @classmethod
    def _size(cls, size):
        b, c, h, w = size
        if b < 1 or c != 3 or not (1 <= h <= 8192 and 1 <= w <= 8192):
            raise ValueError(f"size {list(size)} must be [B >= 1, 3, H, W] with H, W in 1..8192")
        return size


# kind (stages.traits.STAGE_KINDS, in its order) -> config model; stages.registry maps the names to runnable kinds.
KIND_CONFIGS: dict[str, type[StageConfig]] = dict(
    zip(STAGE_KINDS, (PretrainConfig, TrainConfig, FinetuneConfig, EvaluateConfig, BenchmarkConfig), strict=True)
)
