"""Exceptions raised by the numerical core."""


class ParameterError(ValueError):
    """A parameter value is outside its allowed range or inconsistent with another.

    The message names the field, the offending value and the bound it violates.
    """

    def __init__(self, field: str, value: object, bound: str) -> None:
        self.field = field
        self.value = value
        self.bound = bound
        super().__init__(f'{field} = {value!r}: {bound}')
