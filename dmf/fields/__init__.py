"""The one field interface every tracer reads (`field`: `Field` and its adapters for scenes, networks and plain
functions) and discrete SDF/BDF grids with their conservative correction (`grids`).

Layer 3 of the pipeline: it imports the base modules, `dmf.geometry` and `dmf.model`."""
from dmf.fields.field import NETWORK_FIELD, Field, field_from_functions, field_from_network, field_from_scene, unit
from dmf.fields.grids import Grid, field_from_grid

__all__ = ["Field", "unit", "field_from_scene", "field_from_functions", "field_from_network", "NETWORK_FIELD",
           "Grid", "field_from_grid"]
