"""Fetch the photographs of the photo-based training scenes (pinned archives, checksum-verified) into
the local cache: ``python -m evidential_fusion.data.fetch_photos [--check]``. See :mod:`.photos`."""

from __future__ import annotations

import argparse
import sys

from .photos import PhotosUnavailableError, fetch_photos


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evidential_fusion.data.fetch_photos",
                                     description="Fetch the photographs of the photo-based training scenes "
                                     "(pinned archives, checksum-verified) into the local cache.")
    parser.add_argument("--check", action="store_true", help="only verify the cache; never download (default: fetch)")
    args = parser.parse_args(argv)
    try:
        folders = fetch_photos(download=not args.check)
    except PhotosUnavailableError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for folder in folders:
        print(folder)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
