"""OCT tool localization (thesis 5.4): a volume scan -> tool tip and axis in {m}.

The public face of ``calib.oct``: the volume type and file contract
(docs/oct-volume-format.md), the pipeline :func:`localize`, and its four steps (plus
the removal of fixed-pattern lines and the separation of the tool from a background
surface, docs/oct-localization.md).
"""

from calib.oct.background import BackgroundOptions, BackgroundSplit, separate_background
from calib.oct.bbox import BoundingBox, BoxOptions, bounding_box, peak_bounds, principal_axes
from calib.oct.cylinder import CylinderFit, CylinderOptions, fit_cylinder
from calib.oct.errors import LocalizationError, VolumeError
from calib.oct.fixed_pattern import FixedPattern, FixedPatternOptions, remove_fixed_pattern
from calib.oct.localize import Localization, LocalizationOptions, localize, localize_each
from calib.oct.split import Split, split_shaft
from calib.oct.surface import SurfaceCloud, SurfaceOptions, extract_surface
from calib.oct.tip import TipEstimate, TipOptions, cumulative_percentage, estimate_tip
from calib.oct.volume import OCTVolume, load_volume, save_volume

__all__ = [
    "BackgroundOptions",
    "BackgroundSplit",
    "BoundingBox",
    "BoxOptions",
    "CylinderFit",
    "CylinderOptions",
    "FixedPattern",
    "FixedPatternOptions",
    "Localization",
    "LocalizationError",
    "LocalizationOptions",
    "OCTVolume",
    "Split",
    "SurfaceCloud",
    "SurfaceOptions",
    "TipEstimate",
    "TipOptions",
    "VolumeError",
    "bounding_box",
    "cumulative_percentage",
    "estimate_tip",
    "extract_surface",
    "fit_cylinder",
    "load_volume",
    "localize",
    "localize_each",
    "peak_bounds",
    "principal_axes",
    "remove_fixed_pattern",
    "save_volume",
    "separate_background",
    "split_shaft",
]
