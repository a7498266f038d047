"""AlignConfig: the Stage III b section of RunConfig."""

from __future__ import annotations

import pytest

from consistentex.align.config import AlignConfig, RuntimeConfig
from consistentex.align.pairs import ERODE_PX
from consistentex.align.sift_flow import SiftFlowConfig
from consistentex.config import RunConfig, load_config
from consistentex.errors import ConfigError


def test_defaults_are_the_library_defaults():
    a = RunConfig().align
    assert a == AlignConfig()
    assert a.sift_flow == SiftFlowConfig() and a.erode_px == ERODE_PX and a.min_overlap == 0.05
    r = RunConfig().runtime
    assert r == RuntimeConfig() and r.workers == 2 and r.dask_address is None


def _stage_specs() -> dict:
    """Every StageSpec the tasks package defines, found in its modules' globals (a new stage is
    picked up without editing this test): ``{"module.NAME": spec}``, each spec once (a module
    that imports another's spec does not count it twice)."""
    import importlib
    import pkgutil

    import consistentex.tasks as pkg
    from consistentex.tasks.runner import StageSpec

    specs, seen = {}, set()
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        mod = importlib.import_module(f"{pkg.__name__}.{info.name}")
        for attr, obj in vars(mod).items():
            if isinstance(obj, StageSpec) and id(obj) not in seen:
                seen.add(id(obj))
                specs[f"{info.name}.{attr}"] = obj
    return specs


def _configs() -> list:
    """A config per method, with and without selection: the cases a callable ``sections`` may
    answer differently."""
    methods = RunConfig.model_fields["method"].annotation.__args__
    return [RunConfig(method=m, select=s) for m in methods for s in (False, True)]


def test_runtime_is_in_no_stage_specs_sections():
    """What would make a rerun redo finished stages because of where it runs: a stage spec that
    lists ``runtime`` among the config sections of its hash. Checked on the specs themselves."""
    specs = _stage_specs()
    # the stages of every method are all found (not an empty loop that passes by accident)
    groups = sorted(spec.group(0) for spec in specs.values())
    assert groups == sorted(["imported", "cameras", "render", "views", "select", "labels", "bake", "metrics",
                             "report", "iter/0/color", "iter/0/flow", "iter/0/warp", "iter/0/labels",
                             "iter/1/focus", "labels"]), groups  # 'labels': a baseline's and the loop's last
    # and the registry lists each of them, in the order a run meets them
    from consistentex.tasks.specs import STAGES

    assert sorted(map(id, STAGES)) == sorted(map(id, specs.values()))
    fields = set(RunConfig.model_fields)
    for cfg in _configs():
        for name, spec in specs.items():
            sections = spec.sections(cfg) if callable(spec.sections) else spec.sections
            assert "runtime" not in sections, (name, cfg.method, sections)
            assert set(sections) <= fields, (name, sections)


def test_runtime_fields_change_no_stage_hash():
    """The hash each stage spec computes (its sections' stage_hash) is the same for two configs
    that differ only in ``runtime``, and differs when a section the spec lists changes."""
    base = RunConfig()
    moved = RunConfig(runtime=RuntimeConfig(workers=7, dask_address="tcp://10.0.0.1:8786", pairs_per_task=3))
    assert base.hash() != moved.hash()  # the runtime change is a change of the config
    for name, spec in _stage_specs().items():
        sections = spec.sections(base) if callable(spec.sections) else spec.sections
        assert base.stage_hash(*sections) == moved.stage_hash(*sections), name
    assert "workers" not in AlignConfig().stage_dict()
    assert AlignConfig(min_overlap=0.2).stage_dict() != AlignConfig().stage_dict()
    assert RunConfig(align=AlignConfig(sift_flow=SiftFlowConfig(wsize=3))).stage_hash("align") != base.stage_hash("align")


def test_overrides_and_one_line_errors():
    c = load_config(None, ["runtime.workers=4", "align.sift_flow.top_wsize=12", "runtime.dask_address=tcp://h:8786"])
    assert c.runtime.workers == 4 and c.align.sift_flow.top_wsize == 12 and c.runtime.dask_address == "tcp://h:8786"
    with pytest.raises(ConfigError, match="runtime.dask_address.*tcp://host:8786"):
        load_config(None, ["runtime.dask_address=myhost"])
    with pytest.raises(ConfigError, match="runtime.workers"):
        load_config(None, ["runtime.workers=0"])
    with pytest.raises(ConfigError, match="align.min_overlap"):
        load_config(None, ["align.min_overlap=1.5"])


def test_flow_config_drops_the_illumination_high_pass_for_adjusted_views_only():
    a = AlignConfig()
    assert a.flow_config(adjusted=False) == SiftFlowConfig() and SiftFlowConfig().illumination_sigma > 0
    assert a.flow_config(adjusted=True) == SiftFlowConfig(illumination_sigma=0.0)
    kept = AlignConfig(adjusted_illumination_sigma=None, sift_flow=SiftFlowConfig(top_wsize=12))
    assert kept.flow_config(adjusted=True) == kept.flow_config(adjusted=False) == SiftFlowConfig(top_wsize=12)
    c = load_config(None, ["align.adjusted_illumination_sigma=4", "align.sift_flow.wsize=3"])
    assert c.align.flow_config(adjusted=True) == SiftFlowConfig(wsize=3, illumination_sigma=4.0)
