"""Filleted L-bracket (machined mounting bracket) -> filleted_part.step.

An 80 x 50 mm base plate and a 10 mm upright with:

* two counter-bored M6 holes in the base and a rounded pocket between them,
* an M8 hole and a slot through the upright,
* a triangular stiffening rib, its sloping edges rounded (1.5 mm), then its roots
  and the base/upright corner filleted together (3 mm, with corner blends),
* 4 mm fillets on the outer vertical edges, 1 mm edge breaks round the top
  of the upright, a filleted pocket floor.

Planes, cylinders, tori and the rolling-ball fillets where fillets meet; a
small valid solid written with p-curves (the STEP default).

Run from anywhere: ``python sample_models/filleted_part.py``; writes next to itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cadquery as cq  # noqa: E402

from _common import out_path, print_report, report, write_step  # noqa: E402

L, W, T = 80.0, 50.0, 10.0     # base length (x), width (y), thickness
H = 55.0                        # upright height above the base top


def build() -> cq.Shape:
    base = cq.Workplane("XY").box(L, W, T, centered=(True, True, False))
    upright = (
        cq.Workplane("XY")
        .box(T, W, H + T, centered=(False, True, False))
        .translate((-L / 2, 0, 0))
    )
    part = base.union(upright)
    # outer vertical edges of the base, far end
    part = part.edges("|Z").edges(">X").fillet(4.0)
    # rib in the middle plane (y = 0), 8 mm thick
    rib = (
        cq.Workplane("XZ")
        .polyline([(-L / 2 + T - 1.0, T - 1.0), (-L / 2 + T + 30.0, T - 1.0), (-L / 2 + T - 1.0, T + 35.0)])
        .close()
        .extrude(4.0, both=True)
    )
    part = part.union(rib)
    # soften the rib's sloping edges first ...
    s = part.val()
    slope = [e for e in s.Edges() if abs(abs(e.Center().y) - 4.0) < 1e-6 and e.geomType() == "LINE"
             and abs(e.startPoint().z - e.endPoint().z) > 1.0 and abs(e.startPoint().x - e.endPoint().x) > 1.0]
    assert len(slope) == 2, len(slope)
    s = s.fillet(1.5, slope)
    # ... then the inner corner + rib roots in one operation (blends where they meet)
    corner = [e for e in s.Edges()
              if abs(e.Center().x - (-L / 2 + T)) < 1e-6 and abs(e.Center().z - T) < 1e-6]
    roots = [e for e in s.Edges()
             if abs(abs(e.Center().y) - 4.0) < 1e-6
             and ((abs(e.Center().z - T) < 1e-6) or abs(e.Center().x - (-L / 2 + T)) < 1e-6)]
    assert len(corner) == 2 and len(roots) == 4, (len(corner), len(roots))
    part = cq.Workplane().add(s.fillet(3.0, corner + roots))

    # counter-bored M6 holes in the base, either side of the rib
    part = (
        part.faces("<Z").workplane(centerOption="CenterOfBoundBox")
        .pushPoints([(15.0, 15.0), (15.0, -15.0)])
        .cboreHole(6.6, 11.0, 6.5)
    )
    # rounded pocket (filleted floor) at the free end of the base
    pocket = (
        cq.Workplane("XY", origin=(28.0, 0, T - 4.0)).rect(12.0, 26.0).extrude(5.0)
        .edges("|Z").fillet(4.0).faces("<Z").edges().fillet(1.5)
    )
    part = part.cut(pocket)
    # M8 hole and slot through the upright
    up = cq.Workplane("YZ", origin=(-L / 2 - 1.0, 0, 0))
    part = part.cut(up.center(14.0, T + 40.0).circle(4.25).extrude(T + 2.0))
    part = part.cut(up.center(-14.0, T + 34.0).slot2D(20.0, 8.5, angle=90).extrude(T + 2.0))
    # edge breaks round the top of the upright
    part = part.edges(cq.selectors.BoxSelector((-L / 2 - 1, -W, T + H - 0.5), (-L / 2 + T + 1, W, T + H + 0.5))).fillet(1.0)

    s = part.val().clean()
    if not s.isValid():
        raise RuntimeError("bracket is not a valid solid")
    return s


def main() -> None:
    step = write_step(build(), out_path("filleted_part.step"), "filleted_part")
    print_report(report(step))


if __name__ == "__main__":
    main()
