"""Phantoms: the library's definition as a request body, and what the API answers."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import NO_CONTROL_CHARS, Key, NotBool, Public


class PhantomPublic(Public):
    id: str
    height: int
    width: int
    outset_x: float
    outset_y: float
    target_x: float
    target_y: float
    created_at: dt.datetime


MAX_PHANTOM_SIDE = 1024
"""The largest phantom image side (pixels); the simulator's is 140."""


MAX_PHANTOM_NODES = 20_000
"""Centerline nodes (about 1 px apart) of one phantom; the shipped one has 413."""


MAX_VESSEL_RADIUS = 32.0


Coordinate = Annotated[float, Field(ge=-4 * MAX_PHANTOM_SIDE, le=4 * MAX_PHANTOM_SIDE, allow_inf_nan=False)]


Side = Annotated[int, NotBool, Field(ge=1, le=MAX_PHANTOM_SIDE)]


NodeIndex = Annotated[int, NotBool, Field(ge=0, lt=MAX_PHANTOM_NODES)]


class PhantomDefinition(BaseModel):
    """The library's ``Phantom.to_json()``, bounded before anything is rasterised: at most
    ``MAX_PHANTOM_SIDE`` pixels a side, ``MAX_PHANTOM_NODES`` nodes, radii up to ``MAX_VESSEL_RADIUS``."""

    id: Key = Field(examples=["default"])
    name: str = Field("", max_length=200, pattern=NO_CONTROL_CHARS)
    shape: tuple[Side, Side] = Field(examples=[[140, 140]], description="(height, width) of the mask")
    nodes: list[tuple[Coordinate, Coordinate]] = Field(min_length=1, max_length=MAX_PHANTOM_NODES,
                                                       description="centerline points (x, y), pixels")
    edges: list[tuple[NodeIndex, NodeIndex]] = Field(max_length=MAX_PHANTOM_NODES)
    radius: list[Annotated[float, Field(gt=0, le=MAX_VESSEL_RADIUS, allow_inf_nan=False)]] = Field(
        min_length=1, max_length=MAX_PHANTOM_NODES, description="vessel radius at each node (pixels)")
    outset_node: NodeIndex
    target_node: NodeIndex


class PhantomCreate(BaseModel):
    """A phantom; the vessel mask is rasterised from the graph if not given."""

    definition: PhantomDefinition
    vessel_mask_png_base64: str | None = Field(None, description="base64 of a grayscale PNG of the definition's "
                                               "shape (pixels over 127 are vessel)")


class PhantomFromMask(BaseModel):
    """The form fields of ``POST /phantoms/from-mask`` beside its ``image`` (a vessel-mask PNG): the new
    phantom's id and where deliveries start and go, in the image's pixels (each snaps to its nearest
    centreline node)."""

    id: Key = Field(examples=["lab-phantom-1"])
    name: str = Field("", max_length=200, pattern=NO_CONTROL_CHARS)
    outset_x: Coordinate
    outset_y: Coordinate
    target_x: Coordinate
    target_y: Coordinate


class CenterlinePreview(BaseModel):
    """A mask image skeletonized, before it is registered: the mask (grey) with its centreline (red)."""

    height: int
    width: int
    vessel_px: int = Field(description="pixels over 127 (vessel)")
    centerline_px: int = Field(description="pixels of the centreline (the skeleton, short spurs pruned)")
    image: str = Field(description="data:image/png;base64,..., one pixel per mask pixel")


class PhantomTarget(BaseModel):
    """A target deliveries on a phantom may be sent to (``Phantom.target_candidates``, and its own)."""

    x: float
    y: float
    node: int = Field(description="the centreline node")
    own: bool = Field(description="true: the phantom's own target")
    bifurcations: int = Field(description="bifurcations on the way from the outset")
    path_px: float = Field(description="length of the correct path from the outset, px")
