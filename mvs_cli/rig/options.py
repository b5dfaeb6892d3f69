"""How ``mvs stereo`` matches a pair (:class:`StereoOptions`): each field declared once, with
the help its command-line option shows (:func:`mvs_cli.cli.rig.stereo_options` makes the
options from these fields). Imports nothing heavy, so that the CLI can read it at start-up."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mvs_cli.errors import StereoInputError

METHODS = ("patchmatch", "sgbm", "block")
COSTS = ("ncc", "ssd", "sad")


def _opt(default: Any, help_text: str, choices: tuple[str, ...] = ()) -> Any:
    return field(default=default, metadata={"help": help_text, "choices": choices})


@dataclass(frozen=True)
class StereoOptions:
    """How ``mvs stereo`` matches a pair; each field's ``metadata["help"]`` says what it does
    (the option ``--<field>`` shows it), ``metadata["choices"]`` its values where fixed."""

    method: str = _opt(
        "patchmatch",
        "Our PatchMatch (two-view), OpenCV's SGBM, or window matching along the rows.",
        METHODS,
    )
    cost: str = _opt("ncc", "block: the window cost.", COSTS)
    window_px: int | None = _opt(
        None, "block and sgbm: window side, odd [px]; default 9 (block), 5 (sgbm)."
    )
    min_disparity: int | None = _opt(None, "Smallest disparity [px]; default 0.")
    num_disparities: int | None = _opt(
        None, "Disparities searched [px]; default calib.txt's ndisp, or a quarter of the width."
    )
    max_diff_px: float = _opt(1.0, "block and sgbm: left-right check tolerance [px].")
    fill: bool = _opt(
        True,
        "Fill the pixels the left-right check rejects from their farther row neighbour, "
        "then give them the colour-weighted median of their 21x21 window, and every pixel "
        "that of its 15x15 window.",
    )
    alpha: float = _opt(0.0, "--rig: rectification crop, 0 only valid pixels, 1 every pixel.")

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise StereoInputError(f"--method {self.method!r}: one of {', '.join(METHODS)}")
        if self.cost not in COSTS:
            raise StereoInputError(f"--cost {self.cost!r}: one of {', '.join(COSTS)}")
        if self.window_px is not None and (self.window_px < 1 or self.window_px % 2 == 0):
            raise StereoInputError(f"--window-px {self.window_px}: must be odd and positive")
        if self.num_disparities is not None and self.num_disparities < 1:
            raise StereoInputError(f"--num-disparities {self.num_disparities}: must be >= 1")
        if not self.max_diff_px > 0:
            raise StereoInputError(f"--max-diff-px {self.max_diff_px}: must be positive")
        if not 0 <= self.alpha <= 1:
            raise StereoInputError(f"--alpha {self.alpha}: must be in [0, 1]")

    @property
    def window(self) -> int:
        if self.window_px is not None:
            return self.window_px
        return 5 if self.method == "sgbm" else 9
