"""Click options shared by several `orchestrate` commands."""

from __future__ import annotations

import click

set_option = click.option(
    "--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
    help="Override a pipeline value, e.g. --set stages.sf.batch_size=8 (repeatable).",
)  # fmt: skip
seed_option = click.option(
    "--seed", "seeds", multiple=True, type=int, help="Run with this seed instead of the file's (repeatable)."
)
device_option = click.option(
    "--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
    help="Where the network runs (auto: CUDA when available, else the CPU).",
)  # fmt: skip


class Size(click.ParamType):
    """An image size `WxH` in pixels, as (W, H)."""

    name = "WxH"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            w, h = (int(x) for x in value.lower().split("x"))
        except ValueError:
            self.fail(f"{value!r}: expected WxH, e.g. 320x96", param, ctx)
        return w, h


class Scale(click.ParamType):
    """A resize factor in (0, 4], or `auto`."""

    name = "FACTOR|auto"

    def convert(self, value, param, ctx):
        if isinstance(value, float) or value == "auto":
            return value
        try:
            factor = float(value)
        except ValueError:
            self.fail(f"{value!r} is neither a factor nor 'auto'", param, ctx)
        if not 0 < factor <= 4:
            self.fail(f"{value!r}: a factor must lie in (0, 4]", param, ctx)
        return factor


def refine_options(radius: int, match: int, passes: int, sgm: bool):
    """--refine RADIUS, --match PX, --passes N and --sgm/--no-sgm, with these defaults
    (stages.evaluation.sharpen)."""
    median = click.option(
        "--refine", type=click.IntRange(0, 64), default=radius, show_default=True, metavar="RADIUS",
        help="Sharpen outlines: a weighted median guided by the left view's colours over a (2 RADIUS + 1)^2 window "
             "(px of the views the network saw; 7 is the measured choice, docs/benchmarks.md). 0: off.",
    )  # fmt: skip
    matched = click.option(
        "--match", type=click.IntRange(0, 32), default=match, show_default=True, metavar="PX",
        help="Before the median, correct each pixel by matching the views within PX of the prediction (normalised "
             "cross-correlation; px of the views the network saw; 8 is the measured choice). 0: off.",
    )  # fmt: skip
    repeated = click.option(
        "--passes", type=click.IntRange(1, 4), default=passes, show_default=True, metavar="N",
        help="Run the match and the median N times, each pass on the last one's result (2 is the measured choice).",
    )  # fmt: skip
    semi_global = click.option(
        "--sgm/--no-sgm", default=sgm, show_default=True,
        help="First, semi-global matching of the views around the network's answer (census cost, 8 paths, "
             "left-right check; a pixel without a reliable match takes the nearest one to its left; esnet.sgm).",
    )  # fmt: skip
    return lambda f: median(matched(repeated(semi_global(f))))


def scale_option(default: str):
    return click.option(
        "--scale", type=Scale(), default=default, show_default=True,
        help="Resize the views by this factor for the network (its disparity comes back at the pair's size). "
             "auto: the factor that brings the pair's disparities to the range the network was trained on "
             "(for a camera unlike the training one's; checkpoints from before it existed need a number).",
    )  # fmt: skip
