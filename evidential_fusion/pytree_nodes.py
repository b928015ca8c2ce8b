"""The package's output types as pytree nodes (``torch.utils._pytree``), so that tools that walk a model's
outputs for tensors see the tensors inside them: ``torch.export`` (a program's outputs must flatten to
tensors), ``torch.utils._pytree.tree_map``, DDP's output hooks. :class:`~evidential_fusion.nig.NIG`,
:class:`~evidential_fusion.compose.BranchOutput` and :class:`~evidential_fusion.compose.FusionOutput`
register themselves where they are defined, through :func:`register_node`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import torch.utils._pytree as pytree

__all__ = ["register_node"]

T = TypeVar("T")


def register_node(
    cls: type[T],
    names: Sequence[str] | Callable[[T], Sequence[str]],
    rebuild: Callable[[list[Any], Any], T],
    context: Callable[[T], Any] = lambda _: None,
    dumpable_context: Callable[[Any], Any] | None = None,
) -> None:
    """Register ``cls`` as a pytree node whose children are the attributes ``names`` (in that order).

    Args:
        cls: the type.
        names: the attributes that hold its tensors (or further nodes: NIGs, dicts of them), or a function
            giving them for an instance (e.g. leaving out an optional attribute that is None, which
            would otherwise be a leaf); ``context`` must then tell ``rebuild`` which ones there are.
        rebuild: ``rebuild(children, context)`` → an instance (children in the order of ``names``).
        context: what else an instance needs to be rebuilt (static for a traced program; default None).
        dumpable_context: the context as JSON for a saved program's tree spec (``torch.export.save``);
            it may raise where a context cannot be saved. Default: the context as it is.

    Example:
        >>> import dataclasses
        >>> import torch
        >>> @dataclasses.dataclass
        ... class Pair:
        ...     a: torch.Tensor
        ...     b: torch.Tensor
        >>> register_node(Pair, ("a", "b"), lambda children, _: Pair(*children))
        >>> doubled = pytree.tree_map(lambda t: 2 * t, Pair(torch.tensor(1.0), torch.tensor(2.0)))
        >>> doubled.b
        tensor(4.)
    """

    def names_of(node: T) -> Sequence[str]:
        return names(node) if callable(names) else names

    def children(node: T) -> tuple[list[Any], Any]:
        return [getattr(node, name) for name in names_of(node)], context(node)

    def children_with_keys(node: T) -> tuple[list[tuple[pytree.KeyEntry, Any]], Any]:
        return [(pytree.GetAttrKey(name), getattr(node, name)) for name in names_of(node)], context(node)

    pytree.register_pytree_node(
        cls,
        children,
        lambda values, node_context: rebuild(list(values), node_context),
        serialized_type_name=f"{cls.__module__}.{cls.__qualname__}",
        to_dumpable_context=dumpable_context,
        from_dumpable_context=None if dumpable_context is None else (lambda dumped: dumped),
        flatten_with_keys_fn=children_with_keys,
    )
