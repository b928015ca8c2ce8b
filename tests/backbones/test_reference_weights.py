"""The project's reference-weight generator reproduces the published seed-0 checksums key by key."""

import json
import zlib
from pathlib import Path

from evidential_fusion_backbones.elfnet.reference_weights import (
    SEED0_CHAINED_CRC32,
    chained_crc32,
    load_manifest,
    make_reference_state_dict,
)

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def test_seed0_matches_published_checksums():
    state = make_reference_state_dict(0)
    manifest = load_manifest()
    assert list(state) == [key for key, _, _ in manifest] and len(state) == 1143
    published = json.loads((FIXTURES / "weights_checksums_seed0.json").read_text())
    per_key = published.get("keys", published)
    mismatched = [k for k, v in state.items() if zlib.crc32(v.numpy().tobytes()) != per_key[k]["crc32"]]
    assert not mismatched, mismatched[:5]
    assert chained_crc32(state.values()) == SEED0_CHAINED_CRC32


def test_other_seeds_differ():
    assert chained_crc32(make_reference_state_dict(1).values()) != SEED0_CHAINED_CRC32
