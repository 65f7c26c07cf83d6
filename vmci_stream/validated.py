"""Structs that validate when they are constructed: the parameters and configuration people write.

msgspec checks a struct's types and constraints when it decodes or converts
one, not in ``__init__``: the messages the service builds for every event
rely on that (constructing one costs nothing). Parameters and configuration
come from people, so constructing a :class:`ValidatedStruct` goes through
:func:`msgspec.convert`, and a bad value, an unknown field or a failed
``__post_init__`` check raises :class:`msgspec.ValidationError` (a ValueError)
naming the field: ``Expected `float` > 0.0 - at `$.rate_hz```.
"""

from __future__ import annotations

from typing import Any, Self

import msgspec


class _ValidatingMeta(msgspec.StructMeta):
    def __call__(cls, *args: object, **fields: Any) -> Any:
        # Positional values are the fields in order: what pickle's reconstruction of a struct passes.
        names: tuple[str, ...] = cls.__struct_fields__
        if len(args) > len(names):
            raise TypeError(f"{cls.__name__} takes at most {len(names)} values, got {len(args)}")
        given = dict(zip(names, args))
        if twice := given.keys() & fields.keys():
            raise TypeError(f"{cls.__name__} got {sorted(twice)} both by position and by name")
        # convert builds the instance itself (not through this call), checking every field on the way.
        return msgspec.convert({**given, **fields}, cls)


class ValidatedStruct(msgspec.Struct, metaclass=_ValidatingMeta, frozen=True, forbid_unknown_fields=True):
    """A frozen struct checked on construction; :meth:`replace` checks the changed copy too.

    A subclass says ``frozen=True`` again: msgspec inherits it, but a type checker reads each class's own.
    """

    def replace(self, **changes: Any) -> Self:
        """A copy with ``changes``, validated (``msgspec.structs.replace`` would not check them)."""
        return type(self)(**{**msgspec.structs.asdict(self), **changes})


def checked(value: object, kind: Any, name: str) -> Any:
    """``value`` converted to ``kind`` (a type with msgspec constraints, often ``Annotated``) as a struct's field
    would be, or a ValueError naming ``name``: a field's rule, applied where a value comes without its struct.

    Examples
    --------
    >>> from typing import Annotated
    >>> checked((0.5,), tuple[Annotated[float, msgspec.Meta(gt=0, lt=1)], ...], "peaks")
    (0.5,)
    >>> checked((1.5,), tuple[Annotated[float, msgspec.Meta(gt=0, lt=1)], ...], "peaks")
    Traceback (most recent call last):
    ...
    ValueError: peaks: Expected `float` < 1.0 - at `$[0]`
    """
    try:
        return msgspec.convert(value, kind)
    except msgspec.ValidationError as error:
        raise ValueError(f"{name}: {error}") from None
