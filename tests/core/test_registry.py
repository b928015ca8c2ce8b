"""Backbone registry: decorators, wildcards, errors, and discovery through real entry points."""

import sys
import textwrap

import pytest
from torch import nn

from evidential_fusion import (
    BackboneRegistryError,
    create_backbone,
    list_backbones,
    register_backbone,
    unregister_backbone,
)


@pytest.fixture
def clean_names():
    added = []
    yield added
    for name in added:
        unregister_backbone(name)


def test_decorator_forms_and_create(clean_names):
    @register_backbone("tiny_net_a")
    def build_a(width: int = 2) -> nn.Module:
        return nn.Linear(width, width)

    @register_backbone
    def build_tiny_net_b() -> nn.Module:
        return nn.Identity()

    register_backbone("tiny_net_c", lambda: nn.ReLU())
    clean_names += ["tiny_net_a", "tiny_net_b", "tiny_net_c"]
    assert create_backbone("tiny_net_a", width=3).in_features == 3
    assert isinstance(create_backbone("tiny_net_b"), nn.Identity)
    assert list_backbones("tiny_net_*") == ["tiny_net_a", "tiny_net_b", "tiny_net_c"]
    assert list_backbones("tiny_net_[ab]") == ["tiny_net_a", "tiny_net_b"]


def test_duplicates_need_force(clean_names):
    register_backbone("tiny_dup", lambda: nn.Identity())
    clean_names.append("tiny_dup")
    with pytest.raises(BackboneRegistryError, match=r"already registered.*force=True"):
        register_backbone("tiny_dup", lambda: nn.ReLU())
    register_backbone("tiny_dup", lambda: nn.ReLU(), force=True)
    assert isinstance(create_backbone("tiny_dup"), nn.ReLU)


def test_unknown_name_lists_known_and_close_matches(clean_names):
    register_backbone("tiny_stereo", lambda: nn.Identity())
    clean_names.append("tiny_stereo")
    with pytest.raises(BackboneRegistryError) as info:
        create_backbone("tiny_sterio")
    message = str(info.value)
    assert "Did you mean 'tiny_stereo'" in message and "Known backbones:" in message


def _write_distribution(root, dist: str, entry_points: dict[str, str], modules: dict[str, str]):
    info = root / f"{dist}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
    lines = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[evidential_fusion.backbones]\n{lines}\n")
    for name, source in modules.items():
        (root / f"{name}.py").write_text(textwrap.dedent(source))


def test_entry_point_discovery_is_lazy_and_reports_broken_ones(tmp_path, monkeypatch):
    _write_distribution(
        tmp_path,
        "third_party_stereo",
        {"ep_good_net": "good_adapter:build", "ep_broken_net": "broken_adapter:build"},
        {
            "good_adapter": """
                from torch import nn
                def build(width=4):
                    return nn.Linear(width, 1)
            """,
            "broken_adapter": "raise ImportError('needs a package that is not installed')\n",
        },
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        names = list_backbones("ep_*")
        assert names == ["ep_broken_net", "ep_good_net"]
        assert "good_adapter" not in sys.modules and "broken_adapter" not in sys.modules  # listing imports nothing
        assert create_backbone("ep_good_net", width=5).in_features == 5
        with pytest.raises(BackboneRegistryError, match=r"third_party_stereo 1\.0.*failed to load.*not installed"):
            create_backbone("ep_broken_net")
    finally:
        for name in ("ep_good_net",):
            unregister_backbone(name)
        sys.modules.pop("good_adapter", None)


def test_project_backbones_are_advertised():
    assert {"pcwnet", "sttr"} <= set(list_backbones())


def test_an_entry_point_name_cannot_be_shadowed_before_its_import(monkeypatch):
    from importlib import metadata

    from evidential_fusion import registry

    advertised = metadata.EntryPoint("far_net", "far_package.adapter:build", registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "_entry_points", lambda: {"far_net": advertised})

    def build(**cfg):
        return nn.Identity()

    with pytest.raises(registry.BackboneRegistryError, match=r"belongs to the entry point 'far_package\.adapter"):
        registry.register_backbone("far_net", build)
    assert "far_net" not in registry._registry
    build.__module__ = "far_package.adapter"  # the entry point's own module registering itself is fine
    registry.register_backbone("far_net", build)
    registry.unregister_backbone("far_net")
    other = lambda **cfg: nn.Identity()  # noqa: E731
    registry.register_backbone("far_net", other, force=True)  # an explicit replacement is allowed
    registry.unregister_backbone("far_net")
