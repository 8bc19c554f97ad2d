"""Convert 3D Slicer's volume rendering presets to voxlight's slicer.json.

Kept for provenance; not used at run time (the package ships the JSON).

    python voxlight/presets/convert_slicer.py [presets.xml] [slicer.json]

Defaults: ../shared/data/presets/slicer-presets.xml next to the repository
(as in the development checkout) and slicer.json next to this script.

Slicer's format (one ``<VolumeProperty>`` per preset): ``colorTransfer`` and
``scalarOpacity`` are flat arrays starting with their value count; colour
entries are ``x r g b``, opacity entries ``x alpha``.  The two functions are
merged onto one value axis (the union of their xs, each interpolated
linearly at the other's points, ends held).  Slicer's scalar opacity is per
unit distance of VTK's sample model (scalar opacity unit distance, 1 mm in
world units), which is voxlight's alpha per mm, so it is copied unchanged.
The gradient opacity is not used.  ``shade``, ``ambient``, ``diffuse``,
``specular`` and ``specularPower`` are kept.

Duplicate xs (DTI-FA-Brain has steps: two points at one x) become a step of
width 1e-4 of the preset's value span: the later point moves right by that
much (voxlight requires strictly increasing values).
"""

from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

SOURCE = ("3D Slicer, Modules/Loadable/VolumeRendering/Resources/presets.xml @ 1a889b0d "
          "(3D Slicer License, BSD-style); https://www.slicer.org")

HERE = Path(__file__).resolve().parent
DEFAULT_XML = HERE.parents[2] / "shared" / "data" / "presets" / "slicer-presets.xml"
DEFAULT_OUT = HERE / "slicer.json"


def parse_array(text: str, width: int, what: str) -> np.ndarray:
    values = [float(v) for v in text.split()]
    count = int(values[0])
    body = values[1:]
    if count != len(body) or count % width:
        raise ValueError(f"{what}: count {count} does not match {len(body)} values of width {width}")
    return np.array(body).reshape(-1, width)


def make_increasing(xs: np.ndarray, span: float) -> np.ndarray:
    """Resolve duplicate xs into narrow steps (see module docstring)."""
    xs = xs.copy()
    eps = 1e-4 * span if span > 0 else 1e-4
    for i in range(1, len(xs)):
        if xs[i] <= xs[i - 1]:
            xs[i] = xs[i - 1] + eps
    return xs


def interp(x: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    return np.interp(x, xs, ys)


def drop_identical(arr: np.ndarray) -> np.ndarray:
    """Drop a point that repeats the previous one exactly (x and values)."""
    keep = [0] + [i for i in range(1, len(arr)) if not np.array_equal(arr[i], arr[i - 1])]
    return arr[keep]


def convert_property(vp: ET.Element) -> dict:
    name = vp.get("name")
    colour = drop_identical(parse_array(vp.get("colorTransfer"), 4, f"{name} colorTransfer"))
    opacity = drop_identical(parse_array(vp.get("scalarOpacity"), 2, f"{name} scalarOpacity"))
    span = max(colour[:, 0].max(), opacity[:, 0].max()) - min(colour[:, 0].min(), opacity[:, 0].min())
    cx = make_increasing(colour[:, 0], span)
    ox = make_increasing(opacity[:, 0], span)
    xs = np.unique(np.concatenate([cx, ox]))
    rows = []
    for x in xs:
        r, g, b = (float(interp(x, cx, colour[:, c])) for c in (1, 2, 3))
        a = float(interp(x, ox, opacity[:, 1]))
        rows.append([round(float(x), 6), round(r, 6), round(g, 6), round(b, 6), round(a, 6)])
    return {
        "points": rows,
        "ambient": float(vp.get("ambient", 0.2)),
        "diffuse": float(vp.get("diffuse", 0.8)),
        "specular": float(vp.get("specular", 0.2)),
        "specular_power": float(vp.get("specularPower", 10)),
    }


def convert(xml_path: Path) -> dict:
    root = ET.parse(xml_path).getroot()
    presets = {}
    for vp in root.iter("VolumeProperty"):
        presets[vp.get("name")] = convert_property(vp)
    return {
        "source": SOURCE,
        "format": ("points are [value, r, g, b, alpha]; value in the volume's units (HU for CT), "
                   "r, g, b in 0..1, alpha = opacity per mm of path (Slicer's scalar opacity per unit "
                   "distance); colour and opacity control points merged onto one value axis"),
        "presets": presets,
    }


def main(argv: list[str]) -> int:
    xml_path = Path(argv[1]) if len(argv) > 1 else DEFAULT_XML
    out_path = Path(argv[2]) if len(argv) > 2 else DEFAULT_OUT
    doc = convert(xml_path)
    lines = ["{",
             f'  "source": {json.dumps(doc["source"])},',
             f'  "format": {json.dumps(doc["format"])},',
             '  "presets": {']
    items = list(doc["presets"].items())
    for k, (name, p) in enumerate(items):
        lines.append(f"    {json.dumps(name)}: {{")
        for key in ("ambient", "diffuse", "specular", "specular_power"):
            lines.append(f"      {json.dumps(key)}: {json.dumps(p[key])},")
        lines.append('      "points": [')
        pts = [f"        {json.dumps(row)}" for row in p["points"]]
        lines.append(",\n".join(pts))
        lines.append("      ]")
        lines.append("    }" + ("," if k < len(items) - 1 else ""))
    lines += ["  }", "}", ""]
    out_path.write_text("\n".join(lines), encoding="utf-8")
    json.loads(out_path.read_text(encoding="utf-8"))  # sanity: valid JSON
    print(f"wrote {len(items)} presets to {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
