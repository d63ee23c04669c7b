"""Checkpoints of the authors' code (macrohuang1993/ESNet) as networks of ours.

model = load_authors_checkpoint("esnet_sceneflow.pth", "esnet")     # -> StereoNet, predicts what theirs predicts
save_model(model, "esnet_sf.pt")                                    # our self-describing format, for load_model

What their files hold (their main.py saves `{'round', 'epoch', 'arch', 'state_dict', 'best_EPE'}`, the state dict
of the net, wrapped in `nn.DataParallel` when trained on several GPUs, so every key then starts with `module.`):
`--arch fadnets` is their `DispNetC` class (the ES-Net paper's FADNetS, FADNet's first network), `esnet` their
`ESNet`, `esnet_m` their `ESNet_M`. The networks are the same as ours layer for layer (DESIGN section 3); only the
names differ, and one channel order:

- names: the module-prefix table below (`_ENCODER`, `_decoder`); inside a module the tensor names agree (a ResBlock
  is `conv1, bn1, conv2, bn2, shortcut.0, shortcut.1` in both; their `iconvK` is a ConvTranspose2d whose weight
  layout (cin, cout, 3, 3) our IConv's state dict also uses).
- conv3_1's input: they concatenate `(conv_redir(conv3_l), corr)`, we `(corr, conv_redir(conv3_l))`. The input
  channels of `conv3_1.conv1.weight` and `conv3_1.shortcut.0.weight` are rotated accordingly.
- their local correlations (`build_corr_two_side`, shifts -2..2), concat orders at the FMM scales and the parameter-
  free warping / channel-norm modules need nothing: the orders agree and those modules hold no tensors.

BatchNorm `num_batches_tracked` counters (PyTorch >= 0.4.1 writes them; a file from an older PyTorch lacks them) are
optional: a missing one is set to 0. They change no output (BatchNorm's momentum is fixed), so nothing is lost.
Any other missing tensor, an unexpected one or a shape that differs is refused, naming the tensor.

The width multiplier (ours) is read from the file: `conv1` has 64 output channels at width 1.0, as all of the
authors' checkpoints are. `to_authors_state_dict` is the inverse mapping (their layout from a model of ours); the
tests build checkpoints in the authors' layout with it, and it can hand weights back to their code.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping

import torch

from .checkpoint import FORMAT, CheckpointLoadError
from .network import ARCHITECTURES, MAX_CORR_DISP, StereoNet

DATA_PARALLEL_PREFIX = "module."
OPTIONAL_SUFFIX = ".num_batches_tracked"
FIRST_LAYER = "conv1.0.weight"  # their first tensor: 64 output channels at width 1.0

# Their module (left) -> ours (right), for every module that holds tensors; the encoder is the same in all three.
_ENCODER = {
    "conv1": "encoder.conv1",  # Sequential(Conv2d, LeakyReLU) in both
    "conv2": "encoder.conv2",
    "conv3": "encoder.conv3",
    "conv_redir": "encoder.conv_redir",
    "conv3_1": "encoder.conv3_1",
    "conv4": "encoder.conv4.0",  # we hold each scale's two ResBlocks in one Sequential
    "conv4_1": "encoder.conv4.1",
    "conv5": "encoder.conv5.0",
    "conv5_1": "encoder.conv5.1",
    "conv6": "encoder.conv6.0",
    "conv6_1": "encoder.conv6.1",
}
# The tensors whose input channels are conv3_1's concat.
_CONV3_1_INPUTS = ("encoder.conv3_1.conv1.weight", "encoder.conv3_1.shortcut.0.weight")


def _decoder(arch: str) -> dict[str, str]:
    """Their decoder names by scale s = 5..0 (ours are lists indexed i = 5 - s), and ESNet-M's Mask-FMM parts."""
    table = {"pred_flow6": "pred6"}
    for i, s in enumerate(range(5, -1, -1)):
        table[f"upconv{s}.0"] = f"upconv.{i}.up"  # their deconv is Sequential(ConvTranspose2d, LeakyReLU)
        table[f"upflow{s + 1}to{s}"] = f"upflow.{i}"
        table[f"iconv{s}"] = f"iconv.{i}"
        table[f"pred_flow{s}"] = f"pred.{i}"
    if arch == "esnet_m":
        for s in (2, 1, 0):
            table[f"upfeature{s}"] = f"matchers.{s}.feat"
            table[f"trade_off_conv{s}"] = f"matchers.{s}.mu"
            table[f"deform{s}"] = f"matchers.{s}.deform"
            if s < 2:  # their bottleneck is Sequential(Conv2d 1x1, ReLU)
                table[f"bottleneck{s}.0"] = f"matchers.{s}.adapt"
    return table


def module_table(arch: str) -> dict[str, str]:
    """Their module prefix -> ours, for `arch` (fadnets, esnet or esnet_m)."""
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown model {arch!r}: expected one of {', '.join(ARCHITECTURES)}")
    return {**_ENCODER, **_decoder(arch)}


def authors_key(arch: str, key: str) -> str:
    """The authors' name of our state-dict key `key` (the longest module prefix of the table that matches)."""
    best = None
    for theirs, ours in module_table(arch).items():
        if key.startswith(ours + ".") and (best is None or len(ours) > len(best[1])):
            best = (theirs, ours)
    if best is None:
        raise KeyError(f"{key!r} has no name in the authors' {arch}")
    return best[0] + key[len(best[1]) :]


def _conv3_1_to_ours(w: torch.Tensor) -> torch.Tensor:
    """Input channels (redir, corr) -> (corr, redir)."""
    redir = w.shape[1] - MAX_CORR_DISP
    return torch.cat([w[:, redir:], w[:, :redir]], 1)


def _conv3_1_to_theirs(w: torch.Tensor) -> torch.Tensor:
    """Input channels (corr, redir) -> (redir, corr)."""
    return torch.cat([w[:, MAX_CORR_DISP:], w[:, :MAX_CORR_DISP]], 1)


def to_authors_state_dict(model: StereoNet) -> dict[str, torch.Tensor]:
    """The state dict the authors' code holds for the same network (no `module.` prefix): the inverse of
    `load_authors_checkpoint`. Tests write checkpoints in their layout with it."""
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    out = {}
    for key, value in model.state_dict().items():
        value = value.detach().cpu().contiguous()
        out[authors_key(model.arch, key)] = _conv3_1_to_theirs(value) if key in _CONV3_1_INPUTS else value
    return out


class AuthorsCheckpointError(CheckpointLoadError):
    """A file that is not a checkpoint of the authors' network for the given arch; one line naming the file and,
    where there is one, the tensor."""


def _shape(shape) -> str:
    return "(" + ", ".join(str(n) for n in shape) + ")"


def _load_failure(exc: Exception) -> str:
    """The reason in torch.load's message, without its advice to load unsafely (weights_only=False)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    if "WeightsUnpickler error:" in text:
        reason = text.split("WeightsUnpickler error:", 1)[1].strip().splitlines()[0]
        return "weights_only refused it: " + reason.split(". Please", 1)[0].rstrip(".") + "; nothing in it ran"
    if text.startswith("Weights only load failed"):  # PyTorch >= 2.6: the reason is a paragraph of its own
        advice = ("Weights only load failed", "Check the documentation", "Please file an issue")
        reasons = [p.strip() for p in text.split("\n\n") if p.strip() and not p.strip().startswith(advice)]
        reason = reasons[0].splitlines()[0] if reasons else "it holds objects other than tensors and plain data"
        return "weights_only refused it: " + reason.rstrip(".") + "; nothing in it ran"
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    return first[:200]


def read_authors_state_dict(path: str | os.PathLike) -> dict[str, tuple[str, torch.Tensor]]:
    """The tensors of an authors' checkpoint: name without `module.` -> (name as in the file, tensor)."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise AuthorsCheckpointError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise AuthorsCheckpointError(f"{path}: is a folder, not a checkpoint file") from None
    except EOFError:
        raise AuthorsCheckpointError(f"{path}: not a checkpoint that loads safely (empty or cut short)") from None
    except Exception as exc:  # not a torch file, or (weights_only) something that would run code on loading
        raise AuthorsCheckpointError(f"{path}: not a checkpoint that loads safely ({_load_failure(exc)})") from None
    if not isinstance(obj, Mapping):
        raise AuthorsCheckpointError(f"{path}: unknown layout: a {type(obj).__name__}, not a dict of tensors")
    if obj.get("format") == FORMAT:
        raise AuthorsCheckpointError(f"{path}: already a checkpoint of this project (use it as it is: load_model)")
    if isinstance(obj.get("state_dict"), Mapping):
        state = obj["state_dict"]
    elif obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        state = obj  # a bare state dict (torch.save(net.state_dict()))
    else:
        top = ", ".join(repr(k) for k in list(obj)[:5]) or "none"
        raise AuthorsCheckpointError(
            f"{path}: unknown layout: neither {{'state_dict': {{...}}}} nor a bare state dict (top-level keys: {top})"
        )
    tensors: dict[str, tuple[str, torch.Tensor]] = {}
    for name, value in state.items():
        if not isinstance(name, str) or not isinstance(value, torch.Tensor):
            raise AuthorsCheckpointError(f"{path}: unknown layout: state_dict entry {name!r} is not a named tensor")
        short = name[len(DATA_PARALLEL_PREFIX) :] if name.startswith(DATA_PARALLEL_PREFIX) else name
        if short in tensors:
            raise AuthorsCheckpointError(f"{path}: tensor '{short}' appears twice (with and without 'module.')")
        tensors[short] = (name, value)
    if "encoder." + FIRST_LAYER in tensors:
        raise AuthorsCheckpointError(
            f"{path}: unknown layout: tensor '{tensors['encoder.' + FIRST_LAYER][0]}' is named as in this project, "
            "not as in the authors' code (save such a model with esnet.models.save_model)"
        )
    return tensors


def _expected(arch: str, width: float) -> dict[str, tuple[str, torch.Size]]:
    """Their tensor name -> (our key, shape) for `arch` at `width`, from a model on the meta device (no memory)."""
    with torch.device("meta"):
        model = StereoNet(arch, width=width)
    return {authors_key(arch, k): (k, v.shape) for k, v in model.state_dict().items()}


def _matches(tensors: Mapping[str, tuple[str, torch.Tensor]], expected: Mapping[str, tuple[str, torch.Size]]) -> bool:
    if any(k not in expected or expected[k][1] != v.shape for k, (_, v) in tensors.items()):
        return False
    return all(k in tensors for k in expected if not k.endswith(OPTIONAL_SUFFIX))


def _hint(tensors, arch: str, width: float) -> str:
    """` (the file matches --arch X)` when another of the three networks fits the file exactly."""
    for other in ARCHITECTURES:
        if other != arch and _matches(tensors, _expected(other, width)):
            return f" (the file matches --arch {other})"
    return ""


def load_authors_checkpoint(path: str | os.PathLike, arch: str, *, max_disp: int = 192) -> StereoNet:
    """Build our `arch` network from a checkpoint of the authors' code (see the module docstring).

    Loads with torch.load(weights_only=True): no pickled code is ever run. Raises AuthorsCheckpointError (a
    ValueError, one line naming the file and the tensor) for an unknown layout, a missing or unexpected tensor or
    a shape mismatch.
    """
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown model {arch!r}: expected one of {', '.join(ARCHITECTURES)}")
    tensors = read_authors_state_dict(path)
    if FIRST_LAYER not in tensors:
        raise AuthorsCheckpointError(
            f"{path}: no tensor '{FIRST_LAYER}' (the authors' first layer): not a checkpoint of their networks"
        )
    first = tensors[FIRST_LAYER][1]
    if first.dim() != 4 or first.shape[1] != 3:
        raise AuthorsCheckpointError(
            f"{path}: tensor '{tensors[FIRST_LAYER][0]}' has shape {_shape(first.shape)}, {arch} needs (64, 3, 7, 7)"
        )
    width = first.shape[0] / 64
    expected = _expected(arch, width)
    at = f"{arch}" + (f" width {width:g}" if width != 1 else "")

    extra = [k for k in tensors if k not in expected]
    if extra:
        n = f"; {len(extra)} unexpected in all" if len(extra) > 1 else ""
        hint = _hint(tensors, arch, width)
        raise AuthorsCheckpointError(f"{path}: unexpected tensor '{tensors[extra[0]][0]}' for {at}{n}{hint}")
    missing = [k for k in expected if k not in tensors and not k.endswith(OPTIONAL_SUFFIX)]
    if missing:
        wrapped = all(name.startswith(DATA_PARALLEL_PREFIX) for name, _ in tensors.values())
        prefix = DATA_PARALLEL_PREFIX if wrapped else ""
        n = f"; {len(missing)} missing in all" if len(missing) > 1 else ""
        hint = _hint(tensors, arch, width)
        raise AuthorsCheckpointError(f"{path}: no tensor '{prefix}{missing[0]}', which {at} needs{n}{hint}")
    for k, (name, value) in tensors.items():
        if value.shape != expected[k][1]:
            hint = _hint(tensors, arch, width)
            raise AuthorsCheckpointError(
                f"{path}: tensor '{name}' has shape {_shape(value.shape)}, {at} needs {_shape(expected[k][1])}{hint}"
            )
        if not (value.is_floating_point() or k.endswith(OPTIONAL_SUFFIX)):
            raise AuthorsCheckpointError(f"{path}: tensor '{name}' holds {value.dtype}, not floating-point weights")

    model = StereoNet(arch, width=width, max_disp=max_disp)
    ours = model.state_dict()
    state = {}
    for k, (key, _) in expected.items():
        value = tensors[k][1] if k in tensors else torch.zeros_like(ours[key])  # an absent num_batches_tracked
        state[key] = _conv3_1_to_ours(value) if key in _CONV3_1_INPUTS else value
    model.load_state_dict(state)
    return model
