"""17 x 7.5 inch five-spoke car wheel rim -> wheel_rim.step + wheel_rim.iges.

Construction (wheel axis = Z, outboard side = +Z, rim centre plane z = 0):

* rim barrel: a rim-section centre line (flange curls, flanges, 5 deg bead
  seats, safety humps, drop well) thickened by a 2-D offset and revolved;
* hub disc: a revolved dished disc (mounting pad at ET 40 mm, hub recessed
  behind flat spoke faces, spline run-outs into the outboard bead seat), fused to the
  barrel, with a fillet on the disc/barrel junction;
* five spoke windows cut through the disc (corners rounded on the cutter, the
  window rims on both disc faces filleted after the cut);
* a tilted weight-saving pocket with a filleted floor behind every spoke;
* five lug-bolt holes on a 114.3 mm PCD with 60 deg conical seats, a 67.1 mm
  centre bore with chamfers, a fillet around the hub mounting pad and a
  valve hole through the drop well.

Written as STEP AP214 (manifold solid B-rep) and as IGES in B-rep mode
(MSBO 186 / shells 514 / faces 510), both without p-curves.

Run from anywhere: ``python sample_models/wheel_rim.py``; writes next to itself.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cadquery as cq  # noqa: E402

from _common import out_path, print_report, report, write_iges, write_step  # noqa: E402

N_SPOKES = 5
PCD_R = 114.3 / 2
BOLT_HOLE_R = 7.0
SEAT_HALF_ANGLE = 30.0  # 60 deg lug seat
CENTER_BORE_R = 67.1 / 2
RIM_THICK = 5.0
HUB_PAD_R = 82.0

# Rim-section centre line in (r, z) [mm]; thickened by RIM_THICK.
RIM_CENTRELINE = [
    (236.0, 104.0),   # outboard flange curl
    (231.0, 99.5),
    (219.0, 98.0),    # flange face
    (216.5, 93.0),
    (214.5, 76.0),    # outboard bead seat
    (217.0, 70.0),    # safety hump
    (213.0, 63.0),
    (196.0, 40.0),    # well wall
    (193.0, 30.0),
    (193.0, -35.0),   # drop well
    (197.0, -45.0),
    (213.0, -63.0),
    (217.0, -70.0),   # inboard hump
    (214.5, -76.0),
    (216.5, -93.0),   # inboard bead seat
    (219.0, -98.0),
    (231.0, -99.5),   # flange face
    (236.0, -104.0),  # inboard flange curl
]

# spoke window outline
WIN_R_IN, WIN_R_OUT = 100.0, 188.0
SPOKE_HALF_W_IN, SPOKE_HALF_W_OUT = 14.0, 22.0


def _radius_z(edge: cq.Edge, t: float = 0.37):
    p = edge.positionAt(t)
    return math.hypot(p.x, p.y), p.z


def make_barrel() -> cq.Solid:
    centre = cq.Wire.makePolygon([cq.Vector(r, 0.0, z) for r, z in RIM_CENTRELINE])
    outline = centre.offset2D(RIM_THICK / 2, "arc")[0]
    face = cq.Face.makeFromWires(outline)
    return cq.Solid.revolve(face, 360.0, cq.Vector(0, 0, 0), cq.Vector(0, 0, 1))


def make_disc() -> cq.Workplane:
    """Dished disc: hub recessed 10 mm behind flat spoke faces, spline run-outs
    blending the spokes into the outboard bead seat."""
    # "XZ" workplane: local x = radius (global X), local y = axial (global Z)
    return (
        cq.Workplane("XZ")
        .moveTo(CENTER_BORE_R, 40.0)
        .lineTo(HUB_PAD_R, 40.0)            # hub mounting face (ET 40)
        .lineTo(96.0, 50.0)
        .lineTo(192.0, 50.0)                # spoke back face
        .spline([(215.0, 64.0)], tangents=[(1, 0), (1, 0.6)], includeCurrent=True)
        .lineTo(215.0, 82.0)                # buried in the barrel wall
        .lineTo(200.0, 84.0)
        .spline([(192.0, 74.0)], tangents=[(-1, -0.5), (-1, 0)], includeCurrent=True)
        .lineTo(96.0, 74.0)                 # spoke front face
        .lineTo(80.0, 64.0)
        .lineTo(CENTER_BORE_R, 64.0)        # recessed hub face
        .close()
        .revolve(360.0, (0, 0, 0), (0, 1, 0))
    )


def make_window_tools() -> cq.Workplane:
    """Five window prisms through the disc, vertical corners rounded."""
    tools = None
    for k in range(N_SPOKES):
        a0 = 2 * math.pi * k / N_SPOKES
        a1 = 2 * math.pi * (k + 1) / N_SPOKES
        am = 0.5 * (a0 + a1)

        def side(a, sign):
            d = (math.cos(a), math.sin(a))
            n = (-sign * math.sin(a), sign * math.cos(a))
            return [(r * d[0] + hw * n[0], r * d[1] + hw * n[1])
                    for r, hw in ((WIN_R_IN, SPOKE_HALF_W_IN), (WIN_R_OUT, SPOKE_HALF_W_OUT))]

        p0, p1 = side(a0, +1)
        p3, p2 = side(a1, -1)
        wp = (
            cq.Workplane("XY", origin=(0, 0, 20))
            .moveTo(*p0)
            .lineTo(*p1)
            .threePointArc((WIN_R_OUT * math.cos(am), WIN_R_OUT * math.sin(am)), p2)
            .lineTo(*p3)
            .threePointArc((WIN_R_IN * math.cos(am), WIN_R_IN * math.sin(am)), p0)
            .close()
            .extrude(90.0)
            .edges("|Z")
            .fillet(9.0)
        )
        tools = wp if tools is None else tools.union(wp)
    return tools


def window_rim_edges(solid: cq.Shape):
    """Edges where the window walls meet the two disc faces."""
    walls = []
    for f in solid.Faces():
        c = f.Center()
        if not (95 < math.hypot(c.x, c.y) < 195 and 38 < c.z < 92):
            continue
        gt = f.geomType()
        if (gt == "PLANE" and abs(f.normalAt().z) < 1e-6) or gt == "CYLINDER":
            walls.append(f)
    edges = []
    for f in walls:
        for e in f.Edges():
            a, b = e.startPoint(), e.endPoint()
            if abs(a.x - b.x) < 1e-6 and abs(a.y - b.y) < 1e-6:
                continue  # vertical wall edge
            if not any(e.isSame(x) for x in edges):
                edges.append(e)
    return edges


def make_pocket_tool(k: int) -> cq.Solid:
    """Slot pocket, 8 mm deep with a filleted floor, in the back of spoke k."""
    r0, r1 = 112.0, 176.0
    tool = (
        cq.Workplane("XY", origin=(0, 0, 58.0))
        .center((r0 + r1) / 2, 0)
        .slot2D(r1 - r0, 15.0)
        .extrude(-20.0)
        .faces(">Z")
        .edges()
        .fillet(3.0)
    ).val()
    return tool.rotate(cq.Vector(0, 0, 0), cq.Vector(0, 0, 1), 360.0 * k / N_SPOKES)


def build() -> cq.Shape:
    wheel = cq.Workplane().add(make_barrel()).union(make_disc())

    # fillet where the spoke run-out meets the inside of the outboard bead seat
    s = wheel.val()
    junction = [e for e in s.Edges()
                if e.geomType() == "CIRCLE"
                and 211.0 < _radius_z(e)[0] < 214.0 and 81.0 < _radius_z(e)[1] < 84.0]
    assert len(junction) == 1, junction
    s = s.fillet(5.0, junction)

    # spoke windows + rim fillets
    s = cq.Workplane().add(s).cut(make_window_tools()).val()
    s = s.fillet(2.5, window_rim_edges(s))

    # pockets behind the spokes
    wheel = cq.Workplane().add(s)
    for k in range(N_SPOKES):
        wheel = wheel.cut(cq.Workplane().add(make_pocket_tool(k)))

    # lug-bolt holes with conical seats (between the spokes)
    seat_r = BOLT_HOLE_R + 16.0 * math.tan(math.radians(SEAT_HALF_ANGLE))
    for k in range(N_SPOKES):
        a = 2 * math.pi * (k + 0.5) / N_SPOKES
        x, y = PCD_R * math.cos(a), PCD_R * math.sin(a)
        for tool in (
            cq.Solid.makeCylinder(BOLT_HOLE_R, 40.0, cq.Vector(x, y, 30.0)),
            cq.Solid.makeCone(BOLT_HOLE_R, seat_r, 16.0, cq.Vector(x, y, 54.0)),
        ):
            wheel = wheel.cut(cq.Workplane().add(tool))

    # valve hole through the drop well, under spoke 0
    valve = cq.Solid.makeCylinder(5.65, 30.0, cq.Vector(180.0, 0.0, 20.0), cq.Vector(1, 0, 0))
    wheel = wheel.cut(cq.Workplane().add(valve))
    s = wheel.val()

    # centre-bore chamfers and hub-pad fillet
    bore = [e for e in s.Edges()
            if e.geomType() == "CIRCLE" and abs(_radius_z(e)[0] - CENTER_BORE_R) < 1e-3]
    assert len(bore) == 2, bore
    s = s.chamfer(1.5, None, bore)
    pad = [e for e in s.Edges()
           if e.geomType() == "CIRCLE" and abs(_radius_z(e)[0] - HUB_PAD_R) < 1e-3
           and abs(_radius_z(e)[1] - 40.0) < 1e-3]
    assert len(pad) == 1, pad
    s = s.fillet(3.0, pad)

    s = s.clean()
    if not s.isValid():
        raise RuntimeError("wheel rim is not a valid solid")
    return s


def main() -> None:
    wheel = build()
    # no p-curves (readers rebuild them): keeps the pair of files near 1 MB
    step = write_step(wheel, out_path("wheel_rim.step"), "wheel_rim", pcurves=False)
    iges = write_iges(wheel, out_path("wheel_rim.iges"), brep_mode=1, pcurves=False)
    for p in (step, iges):
        print_report(report(p))


if __name__ == "__main__":
    main()
