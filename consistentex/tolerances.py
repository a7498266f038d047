"""The numeric tolerances shared by several stages, in one place.

Lengths in the unit frame are fractions of the mesh's bounding-sphere radius (1 there, see
:mod:`consistentex.mesh`); pixel widths are of the views' images.
"""

from __future__ import annotations

#: A point is visible in a view when its depth there agrees with the view's depth buffer within
#: this (unit frame), and it faces the camera (:func:`consistentex.correspond.visible_in`).
DEPTH_TOLERANCE = 0.01

#: Depth jump (unit frame) between neighbouring pixels that counts as a discontinuity. Neighbours
#: on one smooth surface differ by about the pixel footprint times the slope (< 0.02 at 256 px
#: and 60 degrees); occlusion boundaries jump by far more (Stage II's reliable samples).
DEPTH_EDGE = 0.05

#: Default width, pixels, of the band along each silhouette left out of the pairwise masks
#: (flows, colour samples): bilinear lookups there mix the object with the background.
ERODE_PX = 2

#: UVs this far outside [0, 1] are clamped instead of refusing the mesh's own UVs (bake.atlas).
UV_TOLERANCE = 1e-4
