"""The library's input error, carrying the name of the field at fault."""

from __future__ import annotations


class InvalidInput(ValueError):
    """Bad input to a public function of the library.

    field: dotted name of the argument at fault, spelled like the proto field
    (e.g. "target_mask", "gripper.spec.min_width"); reason: an UPPER_SNAKE code
    such as "NOT_RIGID"; the message says the offending value.
    """

    def __init__(self, field: str, message: str, reason: str = "INVALID_VALUE") -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = reason
        self.description = message
