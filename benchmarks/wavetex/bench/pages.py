"""Page size of the version 4 page digests: manifest bytes against the bytes a close-up
fetches beyond its plan (docs/format.md, "Version 4").

    python -m wavetex.bench.pages FILE.wct

For each page size (4, 8, 16, 64 KiB): the digests' bytes for the file and for a 12 GiB
container; then the region plans of close-ups 1/64 to 1/8 of the width at the two finest
levels, exact and widened to whole pages (``container.page_span``, merged), as the render
client fetches them.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from wavetex.encoder.container import PAGE_DIGEST_BYTES, Container, page_span
from wavetex.encoder.plan import merge_ranges, region_plan

PAGE_SIZES = (4 << 10, 8 << 10, 16 << 10, 64 << 10)
REGIONS = (1 / 64, 1 / 32, 1 / 16, 1 / 8)  # close-up widths, from x = y = 0.4
DIGEST_HEX = 2 * PAGE_DIGEST_BYTES  # JSON bytes per page (hex)


def report(path: str) -> list[str]:
    """The lines of the report for the container at ``path``."""
    c = Container.open(path)
    m = c.manifest
    total = sum(s.nbytes for s in m.blobs.values())
    lines = [f"{path}: shape {m.shape}, {total / 2**20:.1f} MiB of blobs"]
    for ps in PAGE_SIZES:
        pages = sum(-(-s.nbytes // ps) for s in m.blobs.values())
        big = 12 * 2**30 // ps * DIGEST_HEX / 1e6
        lines.append(
            f"{ps >> 10} KiB pages: {pages * DIGEST_HEX} B of digests; a 12 GiB container"
            f" {big:.1f} MB"
        )
    for width in REGIONS:
        box = ((0.4, 0.4 + width), (0.4, 0.4 + width))
        for level in (m.levels, m.levels - 1):
            ranges = region_plan(c, level, box).ranges
            exact = sum(e - s for r in ranges.values() for s, e in r)
            out = [f"close-up {width:.4f} level {level}: exact {exact / 1024:.0f} KiB"]
            for ps in PAGE_SIZES:
                wide = sum(
                    e - s
                    for name, r in ranges.items()
                    for s, e in merge_ranges(
                        [page_span(s, e, ps, m.blobs[name].nbytes) for s, e in r]
                    )
                )
                out.append(
                    f"{ps >> 10} KiB {wide / 1024:.0f} KiB (+{100 * (wide / exact - 1):.0f}%)"
                )
            lines.append("; ".join(out))
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m wavetex.bench.pages FILE.wct", file=sys.stderr)
        return 2
    print("\n".join(report(args[0])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
