"""Objects the hand holds: exact 2D profiles (mm) in the object's own frame.

One concern per module:

- `polygons`: polygon algorithms (area, centroid, convexity, simplicity,
  convex decomposition);
- `profiles`: `ObjectProfile` and its constructors from a circle or a polygon;
- `shapes`: the built-in test objects (`OBJECT_NAMES`);
- `files`: user objects read from YAML;
- `lookup`: `get_object`, a profile from a built-in name or a YAML path;
- `descriptor`: the profile descriptor given to models.

Every public name is importable from `handplan.objects` itself.
"""

from handplan.objects.descriptor import PROFILE_DESCRIPTOR, profile_descriptor
from handplan.objects.files import MAX_OBJECT_VERTICES, OBJECT_SIZE_RANGE, load_object_yaml
from handplan.objects.lookup import get_object
from handplan.objects.polygons import convex_decomposition, is_convex, is_simple, polygon_area, polygon_centroid
from handplan.objects.profiles import CIRCLE_VERTICES, ObjectProfile, circle_profile, polygon_from_points
from handplan.objects.shapes import CRESCENT_OFFSET, OBJECT_DESCRIPTIONS, OBJECT_NAMES, REFERENCE_OBJECTS

__all__ = [
    "ObjectProfile",
    "OBJECT_NAMES",
    "REFERENCE_OBJECTS",
    "OBJECT_DESCRIPTIONS",
    "CIRCLE_VERTICES",
    "CRESCENT_OFFSET",
    "OBJECT_SIZE_RANGE",
    "MAX_OBJECT_VERTICES",
    "get_object",
    "load_object_yaml",
    "polygon_from_points",
    "circle_profile",
    "polygon_area",
    "polygon_centroid",
    "is_convex",
    "is_simple",
    "convex_decomposition",
    "PROFILE_DESCRIPTOR",
    "profile_descriptor",
]
