"""Every stage of a run, in order: one :class:`~consistentex.tasks.runner.StageSpec` each, with
its store group, the config sections and upstream groups its result depends on, and the one
compute function (in :mod:`.stages`, :mod:`.alternate`, :mod:`.sift_pairs`, :mod:`.finish`).

:func:`~consistentex.tasks.runner.run_stage` is the one way a stage is run: it hashes, skips,
times, writes and marks each alike, so every group of a run store has its completion marker
written there and nowhere else. ``{t}`` in a group is the alternation index, ``{t1}`` is t + 1.
The store's layout: :mod:`consistentex.tasks.store`.
"""

from __future__ import annotations

from .alternate import (
    COLOR as COLOR_GROUP,
    LABELS as LABELS_GROUP,
    WARP as WARP_GROUP,
    compute_color,
    compute_final_labels,
    compute_focus,
    compute_labels,
    compute_warp,
    labels_stage,
    labels_upstream,
    warp_stage,
)
from .finish import OUTPUT_FILES, compute_bake, compute_metrics, compute_report
from .sift_pairs import compute_flows, flow_stage, focus_stage, plan_flows, regions_salt, residual_salt
from .runner import FanOut, StageSpec
from .stages import (
    baseline_labels_sections,
    cameras_salt,
    compute_baseline_labels,
    compute_cameras,
    compute_imported,
    compute_render,
    compute_select,
    compute_views,
    input_sources,
    transforms_path,
)

#: Store groups of the stages that have one name for the whole run.
IMPORTED_GROUP, CAMERAS_GROUP, RENDER_GROUP, VIEWS_GROUP, SELECT_GROUP = "imported", "cameras", "render", "views", "select"
FLOWS_GROUP, FOCUS_GROUP = "iter/{t}/flow", "iter/{t1}/focus"
FINAL_LABELS_GROUP, BAKE_GROUP, METRICS_GROUP, REPORT_GROUP = "labels", "bake", "metrics", "report"


def _every_result_section(cfg) -> tuple:
    """The report shows the whole resolved config (its hash too): every section but ``runtime``."""
    return tuple(k for k in type(cfg).model_fields if k != "runtime")


# --- before the loop -----------------------------------------------------------------------------

#: Views made elsewhere (``--views`` only): images, masks, cameras.
IMPORTED = StageSpec(IMPORTED_GROUP, (), lambda t: [], compute_imported, salt=input_sources)
#: The candidate cameras: the rig, or the imported views' (read from ``imported``, whose key is
#: the views' path, which this stage's salt holds too: no upstream, so the stores of earlier
#: versions keep their cameras and everything after them).
CAMERAS = StageSpec(CAMERAS_GROUP, ("rig",), lambda t: [], compute_cameras, salt=cameras_salt)
RENDER = StageSpec(RENDER_GROUP, ("rig",), lambda t: [CAMERAS_GROUP], compute_render)
#: Stage I: the candidate views (imported, synthetic or by diffusion).
VIEWS = StageSpec(VIEWS_GROUP, ("perturb", "seed", "generate"), lambda t: [CAMERAS_GROUP, RENDER_GROUP], compute_views,
                  salt=input_sources, outputs=lambda ctx: [transforms_path(ctx)])
#: Stage II: view selection. What follows depends on the views it kept, not on how it chose them.
SELECT = StageSpec(SELECT_GROUP, ("selection", "select"), lambda t: [RENDER_GROUP, VIEWS_GROUP], compute_select,
                   content=("indices",))
#: A baseline's labels (instead of the loop).
BASELINE_LABELS = StageSpec(FINAL_LABELS_GROUP, baseline_labels_sections,
                            lambda t: [RENDER_GROUP, VIEWS_GROUP, SELECT_GROUP], compute_baseline_labels)

# --- the alternation of method 'full' (t = 0, 1, ...) --------------------------------------------

#: Stage III a, once (t = 0): colour adjustment.
#: With selection.regions, also the views' usable masks (the regions the other views contradict cut out).
COLOR = StageSpec(COLOR_GROUP, ("color",), lambda t: [RENDER_GROUP, VIEWS_GROUP, SELECT_GROUP], compute_color,
                  salt=regions_salt)
#: Stage III b: pairwise SIFT flows, one item per overlapping pair (a fan-out stage).
#: With alternation.residual, iteration t >= 1's are of iteration t-1's warped views (upstream).
FLOWS = StageSpec(FLOWS_GROUP, ("align",),
                  lambda t: [RENDER_GROUP, VIEWS_GROUP, SELECT_GROUP, COLOR_GROUP, focus_stage(t)]
                  + ([warp_stage(t - 1)] if t > 0 else []),
                  fanout=FanOut(key="pairs", plan=plan_flows, compute=compute_flows), salt=residual_salt)
#: Stage III c: the joint warp. Both iter/0/flow and iter/<t>/flow are upstream (which one it
#: reads follows alternation.reflow / .residual; one that appears or goes changes the fingerprint), and
#: iter/<t-1>/warp, whose controls start iteration t's warp (warp.warm_start).
WARP = StageSpec(WARP_GROUP, ("warp",), lambda t: [COLOR_GROUP, flow_stage(0), flow_stage(t), focus_stage(t)]
                 + ([warp_stage(t - 1)] if t > 0 else []), compute_warp, salt=residual_salt)
#: Stage IV: per-face labels by TRW-S.
LABELS = StageSpec(LABELS_GROUP, ("stitch",), labels_upstream, compute_labels)
#: The cuts of iteration t's labels, dilated: iteration t + 1's focused overlaps.
FOCUS = StageSpec(FOCUS_GROUP, ("stitch",), lambda t: [labels_stage(t), flow_stage(0)], compute_focus)
#: The last iteration's labels as the run's labels.
FINAL_LABELS = StageSpec(FINAL_LABELS_GROUP, ("method", "alternation", "stitch"), lambda t: [labels_stage(t)],
                         compute_final_labels)

# --- after the loop --------------------------------------------------------------------------------

BAKE = StageSpec(BAKE_GROUP, ("bake", "method"), lambda t: [RENDER_GROUP, VIEWS_GROUP, SELECT_GROUP, FINAL_LABELS_GROUP],
                 compute_bake, outputs=lambda ctx: [ctx.out_dir / f for f in OUTPUT_FILES])
METRICS = StageSpec(METRICS_GROUP, ("eval", "rig", "seed"), lambda t: [BAKE_GROUP, FINAL_LABELS_GROUP], compute_metrics,
                    outputs=lambda ctx: [ctx.out_dir / "metrics.json"])
REPORT = StageSpec(REPORT_GROUP, _every_result_section,
                   lambda t: [VIEWS_GROUP, SELECT_GROUP, FINAL_LABELS_GROUP, BAKE_GROUP, METRICS_GROUP], compute_report,
                   outputs=lambda ctx: [ctx.out_dir / "report.html"])

#: Every stage in the order a run meets it (a baseline runs BASELINE_LABELS instead of the
#: alternation; ``imported`` runs with ``--views`` only).
STAGES = (IMPORTED, CAMERAS, RENDER, VIEWS, SELECT, BASELINE_LABELS, COLOR, FLOWS, WARP, LABELS, FOCUS, FINAL_LABELS,
          BAKE, METRICS, REPORT)
