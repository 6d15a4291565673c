"""Objects: the simulator-facing :class:`ObjectSpec` and (issue 3) the registry."""

from karl.objects.spec import PRIMITIVES, GeomPart, ObjectSpec, primitive_object

__all__ = ["PRIMITIVES", "GeomPart", "ObjectSpec", "primitive_object"]
