"""Backbone registry: register, create and list stereo branches by name.

Three ways in, one namespace:

* in code: ``@register_backbone("my_net") def build(**cfg) -> nn.Module``;
* a call: ``register_backbone("my_net", build)``;
* from another installed distribution, with no change to this package, an entry point in the group
  ``evidential_fusion.backbones``::

      [project.entry-points."evidential_fusion.backbones"]
      my_net = "my_pkg.adapter:build"

Entry points are discovered lazily: listing reads only their names, and an entry point is imported
the first time its name is asked for. A broken one fails only then, with a message naming its
distribution.
"""

from __future__ import annotations

import difflib
import fnmatch
from collections.abc import Callable
from importlib import metadata
from typing import Any, overload

from torch import nn

ENTRY_POINT_GROUP = "evidential_fusion.backbones"

Builder = Callable[..., nn.Module]
_registry: dict[str, Builder] = {}


class BackboneRegistryError(KeyError):
    """Unknown, duplicate or broken backbone name."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly
        return str(self.args[0]) if self.args else ""


def _same_builder(a: Builder, b: Builder) -> bool:
    """The same object, or the same module-level function defined again (a module reload)."""
    if a is b:
        return True
    qualname = getattr(a, "__qualname__", "<")
    return "<" not in qualname and (a.__module__, qualname) == (
        getattr(b, "__module__", None),
        getattr(b, "__qualname__", None),
    )


def _add(name: str, builder: Builder, force: bool) -> Builder:
    if not callable(builder):
        raise TypeError(f"backbone {name!r}: the builder must be callable, got {type(builder).__name__}")
    if not name or not isinstance(name, str):
        raise ValueError(f"backbone names must be non-empty strings, got {name!r}")
    existing = _registry.get(name)
    if existing is not None and not force and not _same_builder(existing, builder):
        raise BackboneRegistryError(
            f"a backbone named {name!r} is already registered ({existing.__module__}.{existing.__qualname__}); "
            "pick another name or pass force=True to replace it"
        )
    if existing is None and not force:
        _refuse_shadowing(name, builder)
    _registry[name] = builder
    return builder


def _refuse_shadowing(name: str, builder: Builder) -> None:
    """Refuse a name that an installed entry point advertises, unless ``builder`` comes from that entry
    point's own module (the entry point registering itself on import)."""
    ep = _entry_points().get(name)
    if ep is None:
        return
    home = ep.value.split(":")[0].strip()
    module = getattr(builder, "__module__", "") or ""
    if module == home or module.startswith(home + "."):
        return
    raise BackboneRegistryError(
        f"the backbone name {name!r} belongs to the entry point {ep.value!r} of {_distribution_name(ep)} (not "
        "imported yet); pick another name or pass force=True to replace it"
    )


@overload
def register_backbone(name: Builder, /) -> Builder: ...
@overload
def register_backbone(
    name: str | None = None, builder: None = None, *, force: bool = False
) -> Callable[[Builder], Builder]: ...
@overload
def register_backbone(name: str, builder: Builder, *, force: bool = False) -> Builder: ...
def register_backbone(name=None, builder=None, *, force=False):
    """Register a backbone builder ``(**cfg) -> nn.Module``.

    Usage: ``@register_backbone``, ``@register_backbone("name")``, ``@register_backbone("name", force=True)``
    or ``register_backbone("name", builder)``. Without a name the function's name is used, minus a
    leading ``build_``. Registering a name twice is an error unless ``force=True`` (re-registering the
    same function, e.g. on a module reload, is allowed).

    Example:
        >>> from torch import nn
        >>> @register_backbone("doctest_identity")
        ... def build_identity(**cfg):
        ...     return nn.Identity()
        >>> list_backbones("doctest_*")
        ['doctest_identity']
        >>> create_backbone("doctest_identity")
        Identity()
        >>> register_backbone("doctest_identity", lambda **cfg: nn.ReLU())
        Traceback (most recent call last):
        ...
        evidential_fusion.registry.BackboneRegistryError: a backbone named 'doctest_identity' is already registered ...
        >>> unregister_backbone("doctest_identity")
    """
    if callable(name) and builder is None:
        fn = name
        return _add(_default_name(fn), fn, force)
    if builder is not None:
        return _add(name, builder, force)

    def decorator(fn: Builder) -> Builder:
        return _add(name or _default_name(fn), fn, force)

    return decorator


def _default_name(fn: Builder) -> str:
    name = getattr(fn, "__name__", None) or type(fn).__name__
    return name.removeprefix("build_")


def _entry_points() -> dict[str, metadata.EntryPoint]:
    found: dict[str, metadata.EntryPoint] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep)
    return found


def installed_builder_specs() -> dict[str, str]:
    """``{"package.module:function": name}`` of the installed backbone entry points, read from the
    packages' metadata (nothing is imported): the import paths a user trusted by installing them."""
    found: dict[str, str] = {}
    for name, ep in _entry_points().items():
        found.setdefault(ep.value.strip(), name)
    return found


def _distribution_name(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return f"{dist.name} {dist.version}" if dist is not None else "an unknown distribution"


def _load_entry_point(name: str, ep: metadata.EntryPoint) -> Builder:
    try:
        obj = ep.load()
    except Exception as err:
        raise BackboneRegistryError(
            f"backbone {name!r} comes from the entry point {ep.value!r} of {_distribution_name(ep)}, "
            f"which failed to load: {type(err).__name__}: {err}. Reinstall or fix that package"
        ) from err
    if name in _registry:  # importing the module registered it (the usual case for decorated builders)
        return _registry[name]
    if not callable(obj):
        raise BackboneRegistryError(
            f"entry point {ep.value!r} of {_distribution_name(ep)} for backbone {name!r} is not callable"
        )
    return _add(name, obj, force=False)


def get_backbone_builder(name: str) -> Builder:
    """The builder registered (in code or by entry point) under ``name``."""
    if name in _registry:
        return _registry[name]
    eps = _entry_points()
    if name in eps:
        return _load_entry_point(name, eps[name])
    known = list_backbones()
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.5)
    hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
    listing = ", ".join(known) if known else "none"
    raise BackboneRegistryError(
        f"unknown backbone {name!r}.{hint} Known backbones: {listing}. Register one with "
        f"@register_backbone or an entry point in the group {ENTRY_POINT_GROUP!r}"
    )


def create_backbone(name: str, **config: Any) -> nn.Module:
    """Build the backbone registered as ``name`` with keyword configuration ``config``."""
    return get_backbone_builder(name)(**config)


def list_backbones(pattern: str = "*") -> list[str]:
    """Sorted names (registered in code or advertised by entry points) matching a shell-style pattern."""
    names = set(_registry) | set(_entry_points())
    return sorted(n for n in names if fnmatch.fnmatchcase(n, pattern))


def unregister_backbone(name: str) -> None:
    """Remove a name registered in code (entry points stay discoverable)."""
    if name not in _registry:
        raise BackboneRegistryError(f"no backbone named {name!r} is registered in code")
    del _registry[name]
