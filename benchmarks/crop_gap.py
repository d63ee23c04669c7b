"""Does a network see the test pairs as well whole as in pieces of its training size? The test error of a trained
network on the same pixels predicted twice: from the whole image, and from crops of the training size (four
corners of each test pair), with less context but the tensor sizes the network was trained on.

    python benchmarks/crop_gap.py STAGE/final.pt SCENEFLOW_ROOT [--crop 128 256] [--split test]

A large gap (whole worse than crops) says the network has not learned to work on inputs larger than its crops.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from esnet.data import EvalTransform, SceneFlow
from esnet.models import load_model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("root")
    p.add_argument("--split", default="test")
    p.add_argument("--crop", type=int, nargs=2, default=[128, 256], metavar=("H", "W"))
    args = p.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.checkpoint).eval()
    data, transform = SceneFlow(args.root, split=args.split), EvalTransform()
    ch, cw = args.crop
    errors: dict[str, list[np.ndarray]] = {"whole image": [], "crops": []}
    with torch.no_grad():
        for i in range(len(data)):
            s = data[i]
            t = transform(s)
            left, right = t["left"][None], t["right"][None]
            h, w = s["disparity"].shape
            whole = model(left, right).disparity[0, 0].numpy()
            for y, x in ((0, 0), (0, w - cw), (h - ch, 0), (h - ch, w - cw)):
                rows, cols = slice(y, y + ch), slice(x, x + cw)
                piece = model(left[..., rows, cols], right[..., rows, cols]).disparity[0, 0].numpy()
                gt, valid = s["disparity"][rows, cols], s["valid"][rows, cols]
                errors["crops"].append(np.abs(piece - gt)[valid])
                errors["whole image"].append(np.abs(whole[rows, cols] - gt)[valid])
    out = {}
    for name, parts in errors.items():
        e = np.concatenate(parts)
        out[name] = {"epe": round(float(e.mean()), 3), "over3": round(float((e > 3).mean() * 100), 1)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
