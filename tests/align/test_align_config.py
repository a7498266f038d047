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


def test_runtime_fields_are_part_of_no_stage_hash():
    base = RunConfig()
    moved = RunConfig(runtime=RuntimeConfig(workers=7, dask_address="tcp://10.0.0.1:8786"))
    for section in ("align", "rig", "selection", "method"):
        assert base.stage_hash(section) == moved.stage_hash(section)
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
