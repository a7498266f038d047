"""Configuration of Stage III b (pairwise SIFT Flow), and of where distributed work runs."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

from consistentex.align.pairs import ERODE_PX
from consistentex.align.sift_flow import SiftFlowConfig


class RuntimeConfig(BaseModel):
    """Where the work runs, not what it computes: part of no stage's hash (nerfstudio keeps machine
    config apart the same way), so moving a run to another cluster reuses every finished stage."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    workers: int = Field(2, ge=1, le=512, description="Worker processes of the local Dask cluster (one thread each); ignored with dask_address.")
    dask_address: str | None = Field(
        None, description="Scheduler address of an existing Dask cluster (tcp://host:8786); None starts a local cluster.")

    @field_validator("dask_address")
    @classmethod
    def _address(cls, v: str | None) -> str | None:
        if v is not None and "://" not in v:
            raise ValueError("expected a scheduler address such as tcp://host:8786")
        return v or None


class AlignConfig(BaseModel):
    """Pairwise dense alignment f_ij / f_ji of the selected views."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sift_flow: SiftFlowConfig = Field(default_factory=SiftFlowConfig, description="SIFT Flow parameters (consistentex.align.sift_flow).")
    min_overlap: float = Field(
        0.05, ge=0.0, le=1.0,
        description="A pair of selected views is aligned when one of them sees at least this fraction of the other's foreground.")
    erode_px: int = Field(ERODE_PX, ge=0, le=64, description="Band, pixels, along both silhouettes left out of the flow masks.")

    def stage_dict(self) -> dict:
        """What the flows depend on."""
        return self.model_dump(mode="json")
