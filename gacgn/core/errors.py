"""The library's input error, carrying the name of the field at fault (a gacgn_client.errors.FieldError)."""

from __future__ import annotations

from gacgn_client.errors import FieldError


class InvalidInput(FieldError, ValueError):
    """Bad input to a public function of the library.

    field: dotted name of the argument at fault, spelled like the proto field
    (e.g. "target_mask", "gripper.spec.min_width"); reason: an UPPER_SNAKE code
    such as "NOT_RIGID"; the message says the offending value.
    """
