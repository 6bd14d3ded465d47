"""How the project draws and prints things, in one place: the colour of each landmark kind (GLB, report,
landmark PNGs) and byte counts for people."""

from __future__ import annotations

from landmarks.types import KIND_COMPACT, KIND_GROUND, KIND_PLANAR

# matplotlib's tab:red / tab:blue / tab:brown, as 0-255 RGB
KIND_COLOURS: dict[str, tuple[int, int, int]] = {
    KIND_PLANAR: (214, 39, 40),
    KIND_COMPACT: (31, 119, 180),
    KIND_GROUND: (140, 86, 75),
}
OTHER_KIND_COLOUR = (127, 127, 127)  # a kind a later minor version may add


def kind_rgb(kind: str) -> tuple[int, int, int]:
    return KIND_COLOURS.get(kind, OTHER_KIND_COLOUR)


def kind_hex(kind: str) -> str:
    """``#rrggbb``, for HTML and matplotlib."""
    return "#{:02x}{:02x}{:02x}".format(*kind_rgb(kind))


def format_bytes(n: float) -> str:
    """A byte count for people: ``812 B``, ``45.3 kB``, ``1.27 MB``, ``2.04 GB`` (SI units)."""
    if n < 1e3:
        return f"{int(n)} B"
    if n < 1e6:
        return f"{n / 1e3:.1f} kB"
    if n < 1e9:
        return f"{n / 1e6:.2f} MB"
    return f"{n / 1e9:.2f} GB"
