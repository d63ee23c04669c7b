"""The data check before a run (issue 16, item 4): pairs/s of `orchestrate data check` on full-size Scene Flow pairs,
cold (no manifest) with 1 and more worker processes and with the default, then warm (nothing changed) and after a
few pairs changed.

    python benchmarks/data_check.py                        # 400 pairs of 960x540 in a temp folder
    python benchmarks/data_check.py --pairs 1000 --workers 1 2 4 --root /data/sf-world --json out.json
    python benchmarks/data_check.py --pairs 2000 --ray             # and a cold check as Ray tasks

The world is written by `orchestrate data synth sceneflow ROOT --pairs N --size 960x540` (reused when ROOT holds one
of N pairs); every check is the command itself (`orchestrate data check sceneflow ROOT --workers W`, Python start
included) with its own empty ESNET_CACHE_DIR when cold. Files just written sit in the page cache: this measures
decoding and checking, not a cold disk.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from esnet.machine import available_cores  # noqa: E402

SUMMARY = re.compile(r"^checked (\d+) pairs \((\d+) unchanged, (\d+) read.*\) in ([\d.]+) s, (.+)$", re.M)


def orchestrate(*args, cache: Path) -> tuple[float, str]:
    env = {**os.environ, "ESNET_CACHE_DIR": str(cache), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "orchestrator", *map(str, args)], env=env, capture_output=True,
                          text=True, check=False)  # fmt: skip
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"orchestrate {' '.join(map(str, args))} failed:\n{done.stdout}\n{done.stderr}")
    return wall, done.stdout


def world(root: Path, pairs: int, size: str, cache: Path) -> float:
    manifest = root / "synthetic.json"
    if manifest.exists():
        m = json.loads(manifest.read_text())
        if m.get("pairs") == pairs and "x".join(map(str, m.get("size", []))) == size:
            return 0.0
    wall, _ = orchestrate("data", "synth", "sceneflow", root, "--pairs", pairs, "--size", size, cache=cache)
    return wall


def one_check(root: Path, cache: Path, workers: int | None, ray: bool = False) -> dict:
    extra = [*(["--workers", workers] if workers else []), *(["--executor", "ray"] if ray else [])]
    wall, out = orchestrate("data", "check", "sceneflow", root, *extra, cache=cache)
    m = SUMMARY.search(out)
    if m is None:
        raise SystemExit(f"no summary line in:\n{out}")
    pairs, unchanged, read, seconds, how = int(m[1]), int(m[2]), int(m[3]), float(m[4]), m[5]
    return {"workers": workers or "default", "how": how, "pairs": pairs, "unchanged": unchanged, "read": read,
            "check_s": seconds, "command_s": round(wall, 2), "pairs_per_s": round(pairs / max(seconds, 0.01), 1),
            "read_per_s": round(read / max(seconds, 0.01), 1) if read else None}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=400)
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--touch", type=int, default=20, help="pairs whose left image is touched before the last check")
    ap.add_argument("--root", type=Path, default=None, help="where the world is written (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--ray", action="store_true", help="also a cold check as Ray tasks (a local Ray of this machine)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="esnet-data-check-") as tmp:
        tmp = Path(tmp)
        root = args.root or tmp / "world"
        gen_s = world(root, args.pairs, args.size, tmp / "cache-synth")
        print(f"world: {args.pairs} pairs of {args.size} at {root} ({gen_s:.0f} s to generate)", flush=True)
        rows = []
        for w in [*args.workers, None]:  # cold: an empty cache each
            rows.append({"run": "cold", **one_check(root, tmp / f"cache-{w or 'default'}", w)})
            print(rows[-1], flush=True)
        if args.ray:  # Ray's start (a few seconds) is in the command's time, and in the check's first tasks
            rows.append({"run": "cold, Ray tasks", **one_check(root, tmp / "cache-ray", None, ray=True)})
            print(rows[-1], flush=True)
        warm_cache = tmp / f"cache-{args.workers[-1]}"
        rows.append({"run": "warm", **one_check(root, warm_cache, args.workers[-1])})
        print(rows[-1], flush=True)
        lefts = sorted((root / "FlyingThings3D" / "frames_finalpass" / "TRAIN").rglob("left/*.png"))[: args.touch]
        for f in lefts:
            st = f.stat()
            os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        rows.append({"run": f"{len(lefts)} touched", **one_check(root, warm_cache, args.workers[-1])})
        print(rows[-1], flush=True)
    result = {"machine": machine(), "cores": available_cores(), "pairs": args.pairs, "size": args.size,
              "generate_s": round(gen_s, 1), "load_average": os.getloadavg(), "rows": rows}  # fmt: skip
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
