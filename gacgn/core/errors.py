"""The library's input errors, carrying the name of the field at fault (gacgn_client.errors.FieldError): bad input,
and input whose work would exceed a bound (CostExceeded, which a server answers with RESOURCE_EXHAUSTED)."""

from __future__ import annotations

from gacgn_client.errors import FieldError


class InvalidInput(FieldError, ValueError):
    """Bad input to a public function of the library.

    field: dotted name of the argument at fault, spelled like the proto field
    (e.g. "target_mask", "gripper.spec.min_width"); reason: an UPPER_SNAKE code
    such as "NOT_RIGID"; the message says the offending value.
    """


class CostExceeded(InvalidInput):
    """Valid input whose work would exceed a bound set before the work starts (e.g. the occupancy checker's query
    points per pose); the message names the bound."""
