"""Render hairbake's scene in Blender Cycles: the peer `hairbake bench speed` times against.

    blender -b --factory-startup -P benches/cycles/render.py -- \
        --hair groom.hair --skin skin.obj --probe grace.hdr --out out/cycles [--samples 16]

The same strands (a cyHair `.hair` file from `hairbake export`), the same skin (its OBJ), the
same lat-long probe lit as hairbake maps it, the built-in camera (eye, target, vertical field of
view) and image size. The strands are a Curves object built by geometry nodes from a mesh of
polylines (Blender 3.4 draws curves only from a Curves object), each point's radius half its
width. Shading is Cycles' own: the Principled Hair BSDF on the strands and a diffuse skin, with
the colours of hairbake's default material; Cycles integrates the full light transport, which is
what hairbake approximates. Prints `render seconds S` (the render alone) at the end; the caller
times the whole command.
"""

import argparse
import math
import struct
import sys
import time

import bpy
from mathutils import Vector


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    p = argparse.ArgumentParser()
    p.add_argument("--hair", required=True)
    p.add_argument("--skin", required=True)
    p.add_argument("--probe", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=768)
    p.add_argument("--eye", default="0,-3.6,1.5")
    p.add_argument("--target", default="0,0,-0.1")
    p.add_argument("--fov", type=float, default=38.0, help="vertical field of view, degrees")
    p.add_argument("--threads", type=int, default=0, help="0: all cores")
    return p.parse_args(argv)


def read_hair(path):
    """Strands as (points, widths) from a cyHair file (the layout `strands::cyhair` writes)."""
    data = open(path, "rb").read()
    if data[:4] != b"HAIR":
        raise SystemExit(f"{path}: not a .hair file")
    strands, points, flags, d_segments = struct.unpack_from("<4I", data, 4)
    d_thickness = struct.unpack_from("<f", data, 20)[0]
    at = 128
    if flags & 1:
        segments = struct.unpack_from(f"<{strands}H", data, at)
        at += 2 * strands
    else:
        segments = [d_segments] * strands
    if not flags & 2:
        raise SystemExit(f"{path}: no points array")
    xyz = struct.unpack_from(f"<{3 * points}f", data, at)
    at += 12 * points
    widths = struct.unpack_from(f"<{points}f", data, at) if flags & 4 else [d_thickness] * points
    return segments, xyz, widths


def build_strands(segments, xyz, widths):
    n = len(widths)
    mesh = bpy.data.meshes.new("strands")
    mesh.vertices.add(n)
    mesh.vertices.foreach_set("co", xyz)
    edges = []
    start = 0
    for s in segments:
        edges.extend(v for i in range(start, start + s) for v in (i, i + 1))
        start += s + 1
    mesh.edges.add(len(edges) // 2)
    mesh.edges.foreach_set("vertices", edges)
    radius = mesh.attributes.new("radius", "FLOAT", "POINT")
    radius.data.foreach_set("value", [0.5 * w for w in widths])
    mesh.update()
    source = bpy.data.objects.new("strand-mesh", mesh)
    bpy.context.scene.collection.objects.link(source)
    source.hide_render = True
    source.hide_viewport = True

    curves = bpy.data.hair_curves.new("hair")
    hair = bpy.data.objects.new("hair", curves)
    bpy.context.scene.collection.objects.link(hair)
    tree = bpy.data.node_groups.new("strands from mesh", "GeometryNodeTree")
    tree.outputs.new("NodeSocketGeometry", "Geometry")
    out = tree.nodes.new("NodeGroupOutput")
    info = tree.nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = source
    info.transform_space = "RELATIVE"
    to_curve = tree.nodes.new("GeometryNodeMeshToCurve")
    set_radius = tree.nodes.new("GeometryNodeSetCurveRadius")
    named = tree.nodes.new("GeometryNodeInputNamedAttribute")
    named.data_type = "FLOAT"
    named.inputs["Name"].default_value = "radius"
    material = tree.nodes.new("GeometryNodeSetMaterial")
    material.inputs["Material"].default_value = hair_material()
    tree.links.new(info.outputs["Geometry"], to_curve.inputs["Mesh"])
    tree.links.new(to_curve.outputs["Curve"], set_radius.inputs["Curve"])
    tree.links.new(named.outputs["Attribute"], set_radius.inputs["Radius"])
    tree.links.new(set_radius.outputs["Curve"], material.inputs["Geometry"])
    tree.links.new(material.outputs["Geometry"], out.inputs["Geometry"])
    modifier = hair.modifiers.new("strands", "NODES")
    modifier.node_group = tree


def hair_material():
    m = bpy.data.materials.new("hair")
    m.use_nodes = True
    nodes = m.node_tree.nodes
    nodes.clear()
    bsdf = nodes.new("ShaderNodeBsdfHairPrincipled")
    bsdf.parametrization = "COLOR"
    bsdf.inputs["Color"].default_value = (0.32, 0.2, 0.12, 1.0)
    output = nodes.new("ShaderNodeOutputMaterial")
    m.node_tree.links.new(bsdf.outputs[0], output.inputs["Surface"])
    return m


def build_skin(path):
    bpy.ops.import_scene.obj(filepath=path, axis_forward="Y", axis_up="Z")
    m = bpy.data.materials.new("skin")
    m.use_nodes = True
    m.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.6, 0.45, 0.38, 1.0)
    for obj in bpy.context.selected_objects:
        obj.data.materials.clear()
        obj.data.materials.append(m)


def build_world(probe):
    world = bpy.data.worlds.new("probe")
    bpy.context.scene.world = world
    world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    env = nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(probe)
    # hairbake's lat-long has u = 1/2 + atan2(y, x) / 2 pi; Cycles', 1/2 - atan2(y, x) / 2 pi:
    # the direction mirrored in y maps one onto the other.
    coords = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.vector_type = "VECTOR"
    mapping.inputs["Scale"].default_value = (1.0, -1.0, 1.0)
    links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    links.new(env.outputs["Color"], nodes["Background"].inputs["Color"])


def build_camera(args):
    eye = Vector(float(v) for v in args.eye.split(","))
    target = Vector(float(v) for v in args.target.split(","))
    data = bpy.data.cameras.new("camera")
    data.sensor_fit = "VERTICAL"
    data.angle_y = math.radians(args.fov)
    cam = bpy.data.objects.new("camera", data)
    cam.location = eye
    cam.rotation_euler = (target - eye).to_track_quat("-Z", "Y").to_euler()
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam


def main():
    args = parse_args()
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    scene = bpy.context.scene
    build_strands(*read_hair(args.hair))
    build_skin(args.skin)
    build_world(args.probe)
    build_camera(args)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = args.width, args.height
    scene.render.resolution_percentage = 100
    if args.threads > 0:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = args.threads
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = args.out + ".png"
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    print(f"render seconds {time.perf_counter() - t:.3f}")


main()
