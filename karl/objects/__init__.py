"""Objects: the simulator-facing :class:`ObjectSpec`, the registry and mesh import.

``load_object("mug")`` resolves names and aliases (case-insensitive) over the user registry
and the built-in objects in ``assets/objects/``, without the grasp pool (the object *with* its
pool comes from :func:`karl.grasping.load_target`); ``register_object`` imports a mesh file.
``resolve_objects("train")`` expands the named object sets (:mod:`karl.objects.sets`).
Mesh import (:mod:`karl.objects.mesh_import`, trimesh + CoACD), the built-in object
generator (:mod:`karl.objects.builtin`), the procedural objects
(:mod:`karl.objects.procedural`) and the sets load lazily.
"""

from karl.objects.registry import (
    BUILTIN_DIR,
    REGISTRY_ENV,
    ObjectEntry,
    ObjectMeta,
    RegistryError,
    find_object,
    known_names,
    list_objects,
    load_object,
    register_object,
    remove_object,
    user_registry_dir,
)
from karl.objects.spec import PRIMITIVES, GeomPart, ObjectSpec, primitive_object

__all__ = [
    "BUILTIN_DIR",
    "PRIMITIVES",
    "REGISTRY_ENV",
    "GeomPart",
    "MeshImportError",
    "ObjectEntry",
    "ObjectMeta",
    "ObjectSpec",
    "RegistryError",
    "find_object",
    "generate_builtin",
    "import_mesh",
    "known_names",
    "list_objects",
    "load_object",
    "object_sets",
    "primitive_object",
    "register_object",
    "remove_object",
    "resolve_objects",
    "user_registry_dir",
]


def __getattr__(name: str):
    if name in ("MeshImportError", "import_mesh"):
        from karl.objects import mesh_import

        return getattr(mesh_import, name)
    if name == "generate_builtin":
        from karl.objects.builtin import generate_builtin

        return generate_builtin
    if name in ("resolve_objects", "object_sets"):
        from karl.objects import sets

        return getattr(sets, name)
    raise AttributeError(f"module 'karl.objects' has no attribute {name!r}")
