#!/usr/bin/env python3
"""Writes the USD fixtures of tests/usd.rs with Pixar's own library (`pip install usd-core`).

The outputs are committed, so the suite needs no Python; run this again only to change them:

    python3 tests/usd/make_fixtures.py

- groom.usda / groom.usdc / groom.usdz: the same stage three ways. `/Fur` is a cubic
  Catmull-Rom BasisCurves (pinned: every CV on the curve) of 24 strands x 6 CVs grown out of
  `/Skin`, a quad-and-triangle Mesh of a unit octahedron-ish cap with authored normals; widths
  per vertex. No transforms, so the .hair written beside (groom.hair) holds the same floats.
- shapes.usda: the other bases, widths interpolations and a transform: `/Shapes/Linear`
  (linear, constant width), `/Shapes/Bspline` (bspline nonperiodic, uniform widths),
  `/Shapes/Bezier` (bezier, varying widths), `/Shapes/CatmullRom` (catmullRom nonperiodic),
  `/Xf/Moved` (linear under an Xform with translate, rotateZ and scale), `/Anim` (a Mesh whose
  points are time-sampled at frames 0, 1 and 2), `/Periodic` (periodic wrap, refused),
  `/Hermite` (refused).
"""
import math
import os
import struct

from pxr import Gf, Sdf, Usd, UsdGeom, UsdUtils, Vt

HERE = os.path.dirname(os.path.abspath(__file__))


def f32(x):
    """x rounded to f32, so that the .hair file holds what USD's float arrays hold."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def skin_mesh():
    # A square cap of 4 quads and 2 triangles around z, normals along +z, tilted at the rim.
    points = [(-1, -1, 0), (0, -1, 0), (1, -1, 0), (-1, 0, 0), (0, 0, 0.2), (1, 0, 0), (-1, 1, 0), (0, 1, 0), (1, 1, 0), (2, 0, 0)]
    counts = [4, 4, 4, 4, 3, 3]
    indices = [0, 1, 4, 3, 1, 2, 5, 4, 3, 4, 7, 6, 4, 5, 8, 7, 2, 9, 5, 5, 9, 8]
    normals = [Gf.Vec3f(*(0.2 * p[0], 0.2 * p[1], 1.0)).GetNormalized() for p in points]
    return points, counts, indices, normals


def strands():
    out = []
    for i in range(24):
        a = 2.0 * math.pi * i / 24.0
        r = 0.3 + 0.5 * ((i * 7) % 24) / 24.0
        x, y = r * math.cos(a), r * math.sin(a)
        cvs = []
        for k in range(6):
            t = k / 5.0
            cvs.append((f32(x + 0.05 * t * math.cos(a + 1.0)), f32(y + 0.05 * t * math.sin(a + 1.0)), f32(0.25 + 0.4 * t + 0.02 * math.sin(3 * t + i))))
        out.append(cvs)
    return out


def widths_of(strands_):
    return [f32(0.004 * (1.0 - 0.6 * k / 5.0)) for s in strands_ for k in range(len(s))]


def write_groom(path):
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    points, counts, indices, normals = skin_mesh()
    mesh = UsdGeom.Mesh.Define(stage, "/Skin")
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in points])
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    mesh.CreateNormalsAttr(normals)
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    s = strands()
    curves = UsdGeom.BasisCurves.Define(stage, "/Fur")
    curves.CreateTypeAttr(UsdGeom.Tokens.cubic)
    curves.CreateBasisAttr(UsdGeom.Tokens.catmullRom)
    curves.CreateWrapAttr(UsdGeom.Tokens.pinned)
    curves.CreateCurveVertexCountsAttr([len(c) for c in s])
    curves.CreatePointsAttr([Gf.Vec3f(*p) for c in s for p in c])
    curves.CreateWidthsAttr(widths_of(s))
    curves.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    return stage


def write_hair(path, strands_, widths):
    # Cem Yuksel's .hair: header, segments, points, thickness.
    n_points = sum(len(c) for c in strands_)
    header = b"HAIR" + struct.pack("<IIIIff3f", len(strands_), n_points, 1 | 2 | 4, 0, 0.0, 1.0, 0.0, 0.0, 0.0)
    header += b"hairbake usd fixture".ljust(88, b"\0")
    body = b"".join(struct.pack("<H", len(c) - 1) for c in strands_)
    body += b"".join(struct.pack("<3f", *p) for c in strands_ for p in c)
    body += b"".join(struct.pack("<f", w) for w in widths)
    with open(path, "wb") as f:
        f.write(header + body)


def write_shapes(path):
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.Scope.Define(stage, "/Shapes")
    line = [(0, 0, 0), (0, 0, 1), (0, 0, 2), (0, 0, 3), (0, 0, 4), (0, 0, 5), (0, 0, 6)]

    def curves(path, type_, basis, wrap, widths, interpolation, pts=line, counts=(7,)):
        c = UsdGeom.BasisCurves.Define(stage, path)
        c.CreateTypeAttr(type_)
        if basis:
            c.CreateBasisAttr(basis)
        if wrap:
            c.CreateWrapAttr(wrap)
        c.CreateCurveVertexCountsAttr(list(counts))
        c.CreatePointsAttr([Gf.Vec3f(*p) for p in pts])
        c.CreateWidthsAttr(widths)
        c.SetWidthsInterpolation(interpolation)
        return c

    curves("/Shapes/Linear", UsdGeom.Tokens.linear, None, None, [0.5], UsdGeom.Tokens.constant)
    curves("/Shapes/Bspline", UsdGeom.Tokens.cubic, UsdGeom.Tokens.bspline, UsdGeom.Tokens.nonperiodic, [0.25, 0.75], UsdGeom.Tokens.uniform, pts=line + line, counts=(7, 7))
    curves("/Shapes/Bezier", UsdGeom.Tokens.cubic, UsdGeom.Tokens.bezier, None, [0.1, 0.2, 0.3], UsdGeom.Tokens.varying)
    curves("/Shapes/CatmullRom", UsdGeom.Tokens.cubic, UsdGeom.Tokens.catmullRom, UsdGeom.Tokens.nonperiodic, [0.1 * k for k in range(1, 8)], UsdGeom.Tokens.vertex)
    curves("/Periodic", UsdGeom.Tokens.cubic, UsdGeom.Tokens.catmullRom, UsdGeom.Tokens.periodic, [0.1], UsdGeom.Tokens.constant)
    curves("/Hermite", UsdGeom.Tokens.cubic, UsdGeom.Tokens.hermite, None, [0.1], UsdGeom.Tokens.constant, pts=line[:6], counts=(6,))
    xf = UsdGeom.Xform.Define(stage, "/Xf")
    xf.AddTranslateOp().Set(Gf.Vec3d(1, 2, 3))
    moved = curves("/Xf/Moved", UsdGeom.Tokens.linear, None, None, [0.5], UsdGeom.Tokens.constant, pts=[(1, 0, 0), (2, 0, 0)], counts=(2,))
    moved.AddRotateZOp().Set(90.0)
    moved.AddScaleOp().Set(Gf.Vec3f(2, 2, 2))
    anim = UsdGeom.Mesh.Define(stage, "/Anim")
    anim.CreateFaceVertexCountsAttr([4])
    anim.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    pa = anim.CreatePointsAttr()
    for frame in (0, 1, 2):
        pa.Set([Gf.Vec3f(0, 0, frame), Gf.Vec3f(1, 0, frame), Gf.Vec3f(1, 1, frame), Gf.Vec3f(0, 1, frame)], Usd.TimeCode(frame))
    stage.GetRootLayer().Save()


def main():
    usda = os.path.join(HERE, "groom.usda")
    stage = write_groom(usda)
    stage.GetRootLayer().Save()
    stage.GetRootLayer().Export(os.path.join(HERE, "groom.usdc"))
    usdz = os.path.join(HERE, "groom.usdz")
    if os.path.exists(usdz):
        os.remove(usdz)
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(os.path.join(HERE, "groom.usdc")), usdz)
    s = strands()
    write_hair(os.path.join(HERE, "groom.hair"), s, widths_of(s))
    write_shapes(os.path.join(HERE, "shapes.usda"))


if __name__ == "__main__":
    main()
