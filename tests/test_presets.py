"""The one preset table: method-dependent defaults, switches, the sweep's variants, the demo."""

import pytest

from consistentex.config import RunConfig, load_config
from consistentex.presets import DEMO_SETTINGS, METHOD_DEFAULTS, PAPER_TABLE, SWITCHES, VARIANTS


@pytest.mark.parametrize("method, select, leveling, blend", [
    ("full", True, False, 0.1), ("average", False, False, 0.0), ("best-view", False, False, 0.0),
    ("mvs", False, True, 0.0)])
def test_unset_fields_follow_the_method(method, select, leveling, blend):
    c = RunConfig.model_validate({"method": method})
    assert (c.select, c.bake.seam_leveling, c.bake.blend_sigma) == (select, leveling, blend)
    # a value given wins over the method's default
    c = load_config(None, ["select=false", "bake.seam_leveling=true", "bake.blend_sigma=0.25"], method=method)
    assert (c.select, c.bake.seam_leveling, c.bake.blend_sigma) == (False, True, 0.25)
    assert set(METHOD_DEFAULTS) == {"select", "selection.views", "bake.seam_leveling", "bake.blend_sigma"}
    assert load_config(None, [], method="full").selection.views is False
    assert load_config(None, ["select=true"], method="mvs").selection.views is True
    assert load_config(None, ["selection.views=true"], method="full").selection.views is True


def test_variants_are_distinct_valid_configs_and_the_cli_switches_make_the_same():
    dumps = {}
    for name, (method, sets) in VARIANTS.items():
        dumps[name] = load_config(None, list(sets), method=method).model_dump(mode="json")
    # every variant a config of its own, but 'full-1-iter': one iteration is the default (measured: benchmarks/README.md)
    assert dumps["full-1-iter"] == dumps["full"]
    distinct = {str(sorted(d.items())) for k, d in dumps.items() if k != "full-1-iter"}
    assert len(distinct) == len(VARIANTS) - 1
    assert set(VARIANTS) - set(PAPER_TABLE) == {"full-residual"} and set(PAPER_TABLE) <= set(VARIANTS)
    assert dumps["full-3-iter"]["alternation"]["iterations"] == 3 and dumps["full-residual"]["alternation"]["iterations"] == 3
    assert dumps["full-no-select"] == load_config(None, [], method="full", select=False).model_dump(mode="json")
    assert dumps["full-no-align"]["alternation"]["align"] is False and dumps["full"]["alternation"]["align"] is True
    assert dumps["full-1-iter"]["alternation"]["iterations"] == 1
    assert set(SWITCHES) == {"--select", "--no-select", "--no-align", "--allow-missing-texture"}


def test_demo_settings():
    c = load_config(None, list(DEMO_SETTINGS))
    assert (c.rig.width, c.rig.height, c.align.max_neighbours, c.warp.stride, c.alternation.iterations) == (256, 256, 4, 3, 1)
    assert c.method == "full"
