"""`nmcompile stage atlas ... --export-dir DIR`: the atlas as images a person can open."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from nmcompile.errors import OutputError
from nmcompile.files import atomic_write

log = logging.getLogger("nmcompile")


def export_atlas_images(normals: np.ndarray, folder: Path, stem: str) -> list[Path]:
    """Write ``<stem>.normals.exr`` (half RGB, ZIP) and ``<stem>.normals.png`` (8-bit, n * 0.5 + 0.5)."""
    import OpenEXR
    from PIL import Image

    exr, png = folder / f"{stem}.normals.exr", folder / f"{stem}.normals.png"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    rgb = np.clip(np.rint((normals.astype(np.float64) * 0.5 + 0.5) * 255.0), 0, 255).astype(np.uint8)

    def write_exr(tmp: Path) -> None:
        with OpenEXR.File(header, {"RGB": np.ascontiguousarray(normals.astype(np.float16))}) as f:
            f.write(str(tmp))

    try:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write(exr, write_exr)
        atomic_write(png, lambda tmp: Image.fromarray(rgb, "RGB").save(tmp, format="PNG", optimize=False))
    except OSError as exc:
        raise OutputError(f"{folder}: cannot write the exported images ({exc})") from None
    log.info("exported %s, %s", exr, png)
    return [exr, png]
