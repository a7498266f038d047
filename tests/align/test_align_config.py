"""AlignConfig: the Stage III b section of RunConfig."""

from __future__ import annotations

import pytest

from consistentex.align.config import AlignConfig
from consistentex.align.pairs import ERODE_PX
from consistentex.align.sift_flow import SiftFlowConfig
from consistentex.config import RunConfig, load_config
from consistentex.errors import ConfigError


def test_defaults_are_the_library_defaults():
    a = RunConfig().align
    assert a == AlignConfig()
    assert a.sift_flow == SiftFlowConfig() and a.erode_px == ERODE_PX and a.min_overlap == 0.05
    assert a.workers == 2 and a.dask_address is None


def test_runtime_fields_are_not_part_of_what_the_flows_depend_on():
    base = AlignConfig().stage_dict()
    assert "workers" not in base and "dask_address" not in base
    assert AlignConfig(workers=7, dask_address="tcp://10.0.0.1:8786").stage_dict() == base
    assert AlignConfig(min_overlap=0.2).stage_dict() != base
    assert AlignConfig(sift_flow=SiftFlowConfig(wsize=3)).stage_dict() != base


def test_overrides_and_one_line_errors():
    c = load_config(None, ["align.workers=4", "align.sift_flow.top_wsize=12", "align.dask_address=tcp://h:8786"])
    assert c.align.workers == 4 and c.align.sift_flow.top_wsize == 12 and c.align.dask_address == "tcp://h:8786"
    with pytest.raises(ConfigError, match="align.dask_address.*tcp://host:8786"):
        load_config(None, ["align.dask_address=myhost"])
    with pytest.raises(ConfigError, match="align.workers"):
        load_config(None, ["align.workers=0"])
    with pytest.raises(ConfigError, match="align.min_overlap"):
        load_config(None, ["align.min_overlap=1.5"])
