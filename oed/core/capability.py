"""Capabilities declared once: by implementing the method that provides them.

An interface lists its optional methods with their documented defaults; a class has the capability when it
overrides them (or, for a capability its `Solution`s provide, when every solution class it declares does).
The flag a caller checks before asking is read off the class, so a third-party model that implements
`source_response` offers it without also setting a flag, and the flag cannot say what the method does not do.
A subclass withdraws an inherited capability by setting the method to None.

    class PDEModel:
        offers_source_response = offered("source_response")
        def source_response(self, ...): raise not_offered(self, "source_response")

A method that has the capability may still refuse a particular input (`NotImplementedError` saying why: the
response kernels of moving sensors, say); that is a refusal of the input, not the absence of the capability.
"""

from __future__ import annotations


def implements(cls: type, interface: type, method: str) -> bool:
    """Whether `cls` has its own `method`, other than the `interface`'s default and not withdrawn (None)."""
    found = getattr(cls, method, None)
    return found is not None and found is not getattr(interface, method)


class offered:
    """A class attribute that reads as True when the class implements every one of `methods` (module
    docstring). The interface is the class the attribute is defined on; with `provided_by`, the name of a class
    attribute listing the classes that provide the methods (a model's solution types), and their `interface`."""

    def __init__(self, *methods: str, provided_by: str | None = None, interface: type | None = None):
        self.methods, self.provided_by, self.interface = methods, provided_by, interface

    def __set_name__(self, owner: type, name: str) -> None:
        if self.provided_by is None:
            self.interface = owner

    def __get__(self, obj, cls: type | None = None) -> bool:
        cls = type(obj) if cls is None else cls
        providers = (cls,) if self.provided_by is None else tuple(getattr(cls, self.provided_by, None) or ())
        return bool(providers) and all(implements(p, self.interface, m) for p in providers for m in self.methods)


class NotOffered(TypeError):
    """An optional method asked of a class that does not implement it: the caller skipped the capability's flag."""


def not_offered(obj, method: str) -> NotOffered:
    """The error the interface's default of an optional `method` raises (the caller should have checked the flag)."""
    return NotOffered(f"{type(obj).__name__} does not implement {method} (check its capability flag first)")
