"""Every named setting of consistentex in one table: the defaults that follow the method, the
ablation switches, the variants of the paper's table (what a sweep runs) and the demo.

Each entry is config overrides in ``--set`` form (``key.sub=value``), so the CLI, a manifest's
``flags`` cell, a sweep and a benchmark that name the same thing make the same config. Pure data
and small helpers: no imports beyond the standard library.
"""

from __future__ import annotations

#: Fields whose default follows ``method`` when the config leaves them unset (None):
#: ``{field: {method: value, "*": value for every other method}}``. Why each differs:
#: ``select`` is Stage II of the paper's method (the baselines use every view); seam leveling is
#: MVS-Texturing's (the paper's method aligns the colours instead); the blend at the labels
#: belongs to the paper's bake.
METHOD_DEFAULTS: dict[str, dict[str, object]] = {
    "select": {"full": True, "*": False},
    # 'full' selects regions, not views: measured better (benchmarks/README.md); a baseline's --select runs the SDP
    "selection.views": {"full": False, "*": True},
    "bake.seam_leveling": {"mvs": True, "*": False},
    "bake.blend_sigma": {"full": 0.1, "*": 0.0},
}

#: The switches of ``consistentex texture`` and of a manifest's ``flags`` cell, as overrides.
SWITCHES: dict[str, str] = {
    "--select": "select=true",
    "--no-select": "select=false",
    "--no-align": "alternation.align=false",
    "--allow-missing-texture": "allow_missing_texture=true",
}

#: The rows of the paper-style table (what ``consistentex sweep --method`` names): a baseline, or
#: the full method with one ablation, each ``(method, overrides)``.
VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "average": ("average", ()),
    "best-view": ("best-view", ()),
    "mvs": ("mvs", ()),
    "full": ("full", ()),
    "full-no-select": ("full", (SWITCHES["--no-select"],)),
    "full-no-align": ("full", (SWITCHES["--no-align"],)),
    "full-1-iter": ("full", ("alternation.iterations=1",)),
    # the paper's loop (up to 3 alternations): the default is one (measured: benchmarks/README.md), so
    # 'full-1-iter' is 'full' itself and this is the table's row for the alternation
    "full-3-iter": ("full", ("alternation.iterations=3",)),
    # not in the paper's table: the alternation refining the last warp (alternation.residual)
    "full-residual": ("full", ("alternation.residual=true", "alternation.iterations=3")),
}
#: ``--method all``: the paper's table (every variant but those after it), in its order.
PAPER_TABLE: tuple[str, ...] = ("average", "best-view", "mvs", "full", "full-no-select", "full-no-align", "full-1-iter",
                                "full-3-iter")

#: What ``consistentex demo`` changes from the defaults so that the main job runs in about a minute
#: on 2 cores (the figures behind each: benchmarks/README.md): 256 x 256 views, each view aligned with
#: its 4 largest overlaps, the warp sampled at every third pixel (one alternation, the default).
DEMO_SETTINGS: tuple[str, ...] = ("rig.width=256", "rig.height=256", "align.max_neighbours=4", "warp.stride=3")


def iterations_override(n: int) -> str:
    """The override of ``--iterations N`` (at most N alternations of alignment and stitching)."""
    return f"alternation.iterations={int(n)}"


def method_default(field: str, method: str):
    """The default of a method-dependent field (:data:`METHOD_DEFAULTS`) for ``method``."""
    by_method = METHOD_DEFAULTS[field]
    return by_method.get(method, by_method["*"])
