"""Text and threshold checks of a model comparison (``mvs sfm-compare``, ``mvs sfm-eval``)."""

from __future__ import annotations

import math

from mvs_cli.eval.sfm.metrics import ModelComparison

# --------------------------------------------------------------------------------------------
# Reporting


def _fmt(x: float, spec: str = ".4g") -> str:
    return "n/a" if not math.isfinite(x) else format(x, spec)


def _names(names: tuple[str, ...], limit: int = 8) -> str:
    if not names:
        return "-"
    shown = ", ".join(names[:limit])
    return shown + (f", ... (+{len(names) - limit} more)" if len(names) > limit else "")


def format_comparison(
    c: ModelComparison, label_a: str = "A", label_b: str = "B", per_image: bool = True
) -> str:
    """A plain-text report for the terminal: registration sets, alignment, error summaries,
    pair AUCs and (``per_image``) one row per common image."""
    al = c.alignment
    lines = [
        f"{label_b} vs {label_a}: {c.num_images_b} vs {c.num_images_a} registered images, "
        f"{c.num_common} in common",
        f"  only in {label_a} ({len(c.only_in_a)}): {_names(c.only_in_a)}",
        f"  only in {label_b} ({len(c.only_in_b)}): {_names(c.only_in_b)}",
        f"  scene size of {label_a} (median camera distance to centroid): {_fmt(c.scene_size_a)}",
        f"Alignment {label_b} -> {label_a}: {al['method']} ({al.get('reason', '')}), "
        f"scale {_fmt(al['scale'], '.6g')}, {al['num_inliers']}/{c.num_common} inliers "
        f"(threshold {_fmt(al['inlier_threshold'])})",
    ]
    if al.get("outliers"):
        lines.append(f"  outliers: {_names(tuple(al['outliers']))}")
    w = 30
    lines += [
        "",
        f"{'after alignment':<{w}}{'median':>12}{'max':>12}",
        f"{'  rotation [deg]':<{w}}{_fmt(c.rotation_median_deg):>12}{_fmt(c.rotation_max_deg):>12}",
        f"{'  position [' + label_a + ' units]':<{w}}"
        f"{_fmt(c.position_median):>12}{_fmt(c.position_max):>12}",
        f"{'  position [/ scene size]':<{w}}"
        f"{_fmt(c.position_median_rel):>12}{_fmt(c.position_max_rel):>12}",
        "",
        f"{f'pairs ({c.pairs.num_pairs}, alignment-free)':<{w}}{'median':>12}{'max':>12}",
        f"{'  relative rotation [deg]':<{w}}"
        f"{_fmt(c.pairs.rotation_median_deg):>12}{_fmt(c.pairs.rotation_max_deg):>12}",
        f"{'  translation direction [deg]':<{w}}"
        f"{_fmt(c.pairs.direction_median_deg):>12}{_fmt(c.pairs.direction_max_deg):>12}",
        "  AUC of max(rotation, direction): "
        + ", ".join(f"@{k} deg {_fmt(v, '.3f')}" for k, v in sorted(c.pairs.auc.items())),
    ]
    if per_image:
        nw = max([len("image")] + [len(e.name) for e in c.per_image])
        lines += ["", f"{'image':<{nw}}  {'rot [deg]':>10}  {'pos':>10}  {'pos [rel]':>10}"]
        for e in c.per_image:
            lines.append(
                f"{e.name:<{nw}}  {_fmt(e.rotation_error_deg):>10}  "
                f"{_fmt(e.position_error):>10}  {_fmt(e.position_error_rel):>10}"
            )
    return "\n".join(lines)


def exceeds(
    c: ModelComparison, max_rotation_deg: float | None, max_position: float | None
) -> list[str]:
    """Reasons (one line each) why ``c`` fails the thresholds; empty when it passes.

    ``max_rotation_deg``: largest allowed per-image rotation error after alignment, degrees.
    ``max_position``: largest allowed per-image position error after alignment, in A's units.
    ``None`` skips that check. Every image counts, outliers of the alignment included.
    """
    reasons: list[str] = []
    checks = (
        (max_rotation_deg, "rotation", lambda e: e.rotation_error_deg, " deg"),
        (max_position, "position", lambda e: e.position_error, ""),
    )
    for limit, what, get, unit in checks:
        if limit is None:
            continue
        bad = [e for e in c.per_image if not get(e) <= limit]  # nan counts as bad
        if bad:
            worst = max(bad, key=lambda e: (math.isnan(get(e)), get(e)))
            reasons.append(
                f"{len(bad)} of {c.num_common} images exceed the {what} error limit "
                f"{limit:g}{unit} (worst: {worst.name}, {_fmt(get(worst))}{unit})"
            )
    return reasons
