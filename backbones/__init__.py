"""Stereo-network adapters for evidential-fusion. Each subpackage registers its builders when imported;
installed, they are also advertised as entry points (group ``evidential_fusion.backbones``), so that
``create_backbone("pcwnet")`` works without importing anything by hand. Nothing is imported here."""
