"""Scene extraction: bpy data -> numpy arrays, through foreach_get, with no per-vertex Python loops."""
from __future__ import annotations

import os
import zlib

import numpy as np

import bpy

from ..nbf_addon.errors import InputError


def _world_triangles(obj, depsgraph, need_uv: bool):
    """Evaluated (modifiers applied) mesh of `obj` in world space, triangulated."""
    eval_obj = obj.evaluated_get(depsgraph)
    mesh = eval_obj.to_mesh()
    try:
        mesh.calc_loop_triangles()
        nv, nt, nl = len(mesh.vertices), len(mesh.loop_triangles), len(mesh.loops)
        co = np.empty(nv * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        tri_vert = np.empty(nt * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri_vert)
        tri_loop = np.empty(nt * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("loops", tri_loop)
        mat_index = np.empty(nt, dtype=np.int32)
        mesh.loop_triangles.foreach_get("material_index", mat_index)
        out = {"material_index": mat_index}
        m = np.array(eval_obj.matrix_world, dtype=np.float64)
        co = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        out["positions"] = co[tri_vert.reshape(-1, 3)]
        if need_uv:
            if not nt:  # before the UV check: no UV map would help it
                raise InputError(f"'{obj.name}' has no faces to bake: its evaluated mesh has none (a mesh of "
                                 "loose vertices or edges, or modifiers that remove every face)")
            uv_layer = mesh.uv_layers.active
            if uv_layer is None:
                raise InputError(f"'{obj.name}' has no UV map: add one (UV > Smart UV Project) and bake again")
            corners = tri_loop.reshape(-1, 3)
            out["uv_maps"] = {}  # every UV map's corner UVs: image textures read theirs (texel_materials)
            for layer in mesh.uv_layers:
                uv = np.empty(nl * 2, dtype=np.float32)
                layer.uv.foreach_get("vector", uv)
                out["uv_maps"][layer.name] = uv.reshape(-1, 2)[corners]
                if layer.active_render:
                    out["uv_render"] = layer.name
            out["uv"] = out["uv_maps"][uv_layer.name]
            out["uv_name"] = uv_layer.name
            out.setdefault("uv_render", uv_layer.name)
            # corner normals respect smooth/flat shading, sharp edges and custom normals
            cn = np.empty(nl * 3, dtype=np.float32)
            mesh.corner_normals.foreach_get("vector", cn)
            # normals transform by |det M| M^-T: the cofactor matrix, defined even when a scale is 0,
            # with its sign flipped for mirrored objects so normals stay outward
            a = m[:3, :3]
            cofactor = np.stack([np.cross(a[:, 1], a[:, 2]), np.cross(a[:, 2], a[:, 0]), np.cross(a[:, 0], a[:, 1])],
                                axis=1)
            if np.linalg.det(a) < 0:
                cofactor = -cofactor
            cn = cn.reshape(-1, 3).astype(np.float64) @ cofactor.T
            cn /= np.maximum(np.linalg.norm(cn, axis=1, keepdims=True), 1e-300)
            out["normals"] = cn[tri_loop.reshape(-1, 3)]
        return out
    finally:
        eval_obj.to_mesh_clear()


def receiver_arrays(obj, depsgraph) -> dict:
    if obj.type != 'MESH':
        raise InputError(f"'{obj.name}' is a {obj.type.lower()}, not a mesh: select mesh objects to bake")
    return _world_triangles(obj, depsgraph, need_uv=True)


GEOMETRY = {'MESH', 'CURVE', 'SURFACE', 'FONT', 'META'}  # the object types whose surfaces render as triangles


def render_collections(scene) -> set:
    """Names of the scene's collections that render: reached from the scene collection through no
    collection disabled for rendering."""
    out, todo = set(), [scene.collection]
    while todo:
        c = todo.pop()
        if c.name not in out:
            out.add(c.name)
            todo += [child for child in c.children if not child.hide_render]
    return out


def renders(obj, view_layer, collections=None) -> bool:
    """obj is visible in the view layer and renders: not disabled for rendering itself, and in at
    least one collection that renders (`collections`: render_collections(scene), for many objects)."""
    if obj.hide_render or not obj.visible_get(view_layer=view_layer):
        return False
    if collections is None:
        collections = render_collections(view_layer.id_data)  # a view layer's id_data is its scene
    return any(c.name in collections for c in obj.users_collection)


def shows_itself(obj) -> bool:
    """Blender renders obj's own surface: it is not an instancer (particle systems of any kind,
    vertex, face or collection instancing) with *Show Instancer for Render* off. Geometry-nodes
    instances only the depsgraph knows of: occluder_triangles looks for those."""
    return obj.show_instancer_for_render or not (obj.is_instancer or len(obj.particle_systems))


def is_occluder(obj, view_layer, collections=None) -> bool:
    """obj casts shadows in Cycles: it has a surface, renders, shows itself (shows_itself) and has
    Shadow ray visibility."""
    return (obj.type in GEOMETRY and renders(obj, view_layer, collections) and obj.visible_shadow
            and shows_itself(obj))


def _local_mesh(obj):
    """(vertices (V, 3) float64, triangles (T, 3) int) of an evaluated object's surface in its own
    space, or None where it has none."""
    try:
        mesh = obj.to_mesh()
    except RuntimeError:  # no surface to make a mesh of
        return None
    try:
        if mesh is None:
            return None
        mesh.calc_loop_triangles()
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        tri_vert = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri_vert)
        return co.reshape(-1, 3).astype(np.float64), tri_vert.reshape(-1, 3)
    finally:
        obj.to_mesh_clear()


def render_differences(obj) -> list[str]:
    """How obj's modifiers render otherwise than the viewport shows them, which the bake (the
    viewport's evaluated mesh) does not see: a modifier on for one and off for the other, or a
    Subdivision or Multiresolution level of its own for renders."""
    out = []
    for m in getattr(obj, "modifiers", ()):
        if m.show_render != m.show_viewport:
            out.append(f"{m.name} is {'on' if m.show_render else 'off'} in renders and "
                       f"{'on' if m.show_viewport else 'off'} in the viewport")
        elif m.show_render and m.type in ('SUBSURF', 'MULTIRES') and m.render_levels != m.levels:
            out.append(f"{m.name} renders at level {m.render_levels}, the viewport's is {m.levels}")
    return out


def occluder_sources(scene, view_layer, depsgraph) -> list:
    """The original objects whose surfaces occlude: the scene's occluders and the sources of its
    instances, each once (for notes about them; occluder_triangles reads the triangles)."""
    collections = render_collections(scene)
    out = {o.name_full: o for o in scene.objects if is_occluder(o, view_layer, collections)}
    for inst in depsgraph.object_instances:
        if inst.is_instance and inst.object.type in GEOMETRY:
            out.setdefault(inst.object.original.name_full, inst.object.original)
    return list(out.values())


def occluder_triangles(scene, view_layer, depsgraph) -> np.ndarray:
    """(T, 3, 3) float32 world triangles of everything that casts shadows in Cycles: meshes, curve
    objects, text, surfaces and metaballs that render and have shadow ray visibility (modifiers
    applied), and the instances of collection instances, particle systems and geometry nodes (each
    at its own transform). An instance is left out where its instancer or its source object is
    hidden from renders or casts no shadow. A mesh instanced many times (a scatter) is made into
    triangles once."""
    collections = render_collections(scene)
    parts = []
    meshes = {}  # an instanced mesh's evaluated data -> its local surface, made once
    parents = set()  # the objects that instance others
    hiding = {}  # parts' index -> their object, where it would hide itself if it instanced others
    for inst in depsgraph.object_instances:
        obj = inst.object
        if inst.is_instance and inst.parent is not None:
            parents.add(inst.parent.original.name_full)
        if obj.type not in GEOMETRY:
            continue
        if inst.is_instance:
            # Cycles takes an instance's ray visibility as its source's and its instancer's together
            source, parent = obj.original, inst.parent.original if inst.parent is not None else None
            if (source.hide_render or not source.visible_shadow
                    or (parent is not None and (not parent.visible_shadow
                                                or not renders(parent, view_layer, collections)))):
                continue
            # an instance's object is a temporary copy; the mesh it shows is its data
            key = obj.data.as_pointer() if obj.type == 'MESH' and obj.data is not None else None
            local = meshes.get(key) if key is not None else None
            if local is None:
                local = _local_mesh(obj)
                if key is not None:
                    meshes[key] = local
        elif is_occluder(obj.original, view_layer, collections):
            local = _local_mesh(obj)
            if not obj.original.show_instancer_for_render:  # hidden after all if it instances (geometry nodes)
                hiding[len(parts)] = obj.original.name_full
        else:
            continue
        if local is None or not len(local[1]):
            hiding.pop(len(parts), None)
            continue
        m = np.array(inst.matrix_world, dtype=np.float64)
        parts.append((local[0] @ m[:3, :3].T + m[:3, 3])[local[1]])
    parts = [p for i, p in enumerate(parts) if hiding.get(i) not in parents]
    if not parts:
        return np.zeros((0, 3, 3), dtype=np.float32)
    return np.concatenate(parts).astype(np.float32)


# ---------------------------------------------------------------- materials
DEFAULT_ALBEDO = (0.8, 0.8, 0.8)
NBF_OUTPUT = "NBF Output"


def _surface_bsdf(material):
    if material is None or not material.use_nodes or material.node_tree is None:
        return None
    # NBF's own output (the shaded texture) is skipped: albedo comes from the user's surface
    outputs = [n for n in material.node_tree.nodes if n.type == 'OUTPUT_MATERIAL' and n.name != NBF_OUTPUT]
    active = [n for n in outputs if n.is_active_output] or outputs
    for out in active:
        for link in out.inputs["Surface"].links:
            return link.from_node
    return None


def _albedo_input(material):
    """The colour socket that sets diffuse albedo, or None for an unsupported surface."""
    node = _surface_bsdf(material)
    if node is None:
        return None
    if node.type == 'BSDF_DIFFUSE':
        return node.inputs["Color"]
    if node.type == 'BSDF_PRINCIPLED':
        return node.inputs["Base Color"]
    return None


def require_pixels(image) -> None:
    """Refuse an image Blender cannot read (a missing, truncated or foreign file): its size is 0."""
    w, h = image.size
    if w == 0 or h == 0:
        raise InputError(f"image '{image.name}' has no pixels (missing file?): reload or replace it")


def image_pixels(image) -> np.ndarray:
    """(H, W, 4) float32 pixels of a bpy Image, bpy row order (row 0 at the bottom)."""
    require_pixels(image)
    w, h = image.size
    px = np.empty(w * h * image.channels, dtype=np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(h, w, image.channels)
    if image.channels < 4:
        px = np.concatenate([px, np.ones((h, w, 4 - image.channels), np.float32)], axis=2)[..., :4]
        if image.channels == 1:
            px[..., 1] = px[..., 2] = px[..., 0]
    return px


def _srgb_to_linear(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _sample_image(image, uv, extension: str = 'REPEAT', interpolation: str = 'Linear') -> np.ndarray:
    """Lookup of an image at (n, 2) UVs -> (n, 3) linear colour, as an Image Texture node reads it:
    its extension (REPEAT, EXTEND: the edge pixels go on, CLIP: black past the image, blended
    into its edge pixels as bilinear lookups blend it, MIRROR)
    and its interpolation (Closest: the nearest pixel; Linear, and Cubic and Smart too: bilinear)."""
    px = image_pixels(image)[..., :3].astype(np.float64)
    if not image.is_float and image.colorspace_settings.name == 'sRGB':
        px = _srgb_to_linear(px)
    h, w = px.shape[:2]
    u, v = uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64)
    if extension == 'MIRROR':  # a period of two images, the second mirrored
        u, v = 1.0 - np.abs(np.mod(u, 2.0) - 1.0), 1.0 - np.abs(np.mod(v, 2.0) - 1.0)
    elif extension == 'REPEAT':
        u, v = np.mod(u, 1.0), np.mod(v, 1.0)

    def pixel(yi, xi):  # wrapped where the image repeats, black past it with Clip, else the edge pixel
        if extension == 'REPEAT':
            return px[yi % h, xi % w]
        out = px[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)]
        if extension == 'CLIP':
            out[(yi < 0) | (yi >= h) | (xi < 0) | (xi >= w)] = 0.0
        return out

    x, y = u * w - 0.5, v * h - 0.5
    if interpolation == 'Closest':
        out = pixel(np.floor(y + 0.5).astype(int), np.floor(x + 0.5).astype(int))
    else:
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        out = ((pixel(y0, x0) * (1 - fx) + pixel(y0, x0 + 1) * fx) * (1 - fy)
               + (pixel(y0 + 1, x0) * (1 - fx) + pixel(y0 + 1, x0 + 1) * fx) * fy)
    if extension == 'CLIP':
        out[(u < 0.0) | (u > 1.0) | (v < 0.0) | (v > 1.0)] = 0.0
    return out


def _live_link(socket):
    """The socket's first link that is not muted (Cycles reads a muted link as none), or None."""
    return next((link for link in socket.links if not link.is_muted), None) if socket.is_linked else None


def _image_uv_map(material, node, warnings=None):
    """The UV map an image texture node reads: the one a UV Map node names on its Vector input,
    else None, the render-active map (what Cycles reads with the Vector unlinked, or linked to a
    Texture Coordinate node's UV)."""
    link = _live_link(node.inputs["Vector"])
    if link is None:
        return None
    source = link.from_node
    if source.type == 'UVMAP':
        return source.uv_map or None
    if warnings is not None and not (source.type == 'TEX_COORD' and link.from_socket.name == "UV"):
        warnings.append(f"material '{material.name}': an image texture's Vector is driven by a '{source.type}' node; "
                        "it is read at the render UV map as it is")
    return None


def _socket_color(material, socket, texel_uv, warnings):
    """(n, 3) colour of a colour socket at the texels: its image texture, read at the texels' UVs
    in the map it reads (`texel_uv(name)`: None for the render-active map), else its value."""
    link = _live_link(socket)
    linked = link.from_node if link is not None else None
    if linked is not None and linked.type == 'TEX_IMAGE' and linked.image is not None:
        uv = texel_uv(_image_uv_map(material, linked, warnings)).astype(np.float64)
        if linked.image.source == 'TILED' and len(uv) and (uv.min() < 0.0 or uv.max() > 1.0):
            warnings.append(f"material '{material.name}': '{linked.image.name}' is a UDIM tiled image and the "
                            "texels' UVs reach past its first tile: only the first tile is read")
        return _sample_image(linked.image, uv, linked.extension, linked.interpolation)
    if linked is not None:
        warnings.append(f"material '{material.name}': {socket.name} is driven by a '{linked.type}' node; "
                        "its unlinked value is used")
    return np.broadcast_to(np.array(socket.default_value[:3], dtype=np.float32), (len(texel_uv(None)), 3))


def texel_materials(obj, material_index: np.ndarray, samples, uv_maps: dict | None = None,
                    uv_render: str | None = None):
    """Per covered texel: diffuse albedo (n, 3), glossy tint (n, 3), roughness (n,), and warnings.

    Image textures are read at each texel's UV in the map they read (`uv_maps`: each map's corner
    UVs, receiver_arrays'; `uv_render`, the render-active map's name), as Cycles reads them: the
    texture's UV map need not be the one baked into (a lightmap). Without `uv_maps`, at the
    baked map's UVs.

    A Diffuse BSDF's Color gives the albedo; a Glossy BSDF gives a GGX glossy tint and roughness.
    A Principled BSDF is split by its Metallic m: albedo (1 - m) Base Color, and a GGX lobe of tint
    m Base Color at its Roughness (the metal's reflection; the dielectric specular layer, about 4%
    at normal incidence, is not shaded). Anything else is diffuse DEFAULT_ALBEDO, with a warning.
    """
    n = len(samples.texel_index)
    albedo = np.tile(np.array(DEFAULT_ALBEDO, dtype=np.float32), (n, 1))
    tint = np.zeros((n, 3), np.float32)
    roughness = np.zeros(n, np.float32)
    warnings = []
    slot_of_texel = material_index[samples.triangle]
    slots = obj.material_slots
    read = {}  # UV map name -> every texel's UV in it

    def uv_in(name):
        name = uv_render if name is None else name
        if uv_maps is None or name not in uv_maps:
            if uv_maps is not None and name is not None:
                warnings.append(f"'{obj.name}' has no UV map '{name}' that an image texture reads: read at its "
                                "baked UV map")
            return samples.uv
        if name not in read:
            corners = uv_maps[name][samples.triangle].astype(np.float64)  # (n, 3, 2)
            read[name] = np.einsum("nk,nkc->nc", samples.barycentric.astype(np.float64), corners)
        return read[name]

    for slot_index in np.unique(slot_of_texel):
        material = slots[slot_index].material if slot_index < len(slots) else None
        sel = slot_of_texel == slot_index
        if material is None:
            continue

        def texel_uv(name, sel=sel):
            return uv_in(name)[sel]

        node = _surface_bsdf(material)
        if node is not None and node.type == 'BSDF_GLOSSY':
            if node.distribution != 'GGX':
                warnings.append(f"material '{material.name}': {node.distribution} Glossy is shaded as "
                                "single-scatter GGX")
            if node.inputs["Roughness"].is_linked:
                warnings.append(f"material '{material.name}': a linked Roughness uses its unlinked value")
            albedo[sel] = 0.0
            tint[sel] = _socket_color(material, node.inputs["Color"], texel_uv, warnings)
            roughness[sel] = float(node.inputs["Roughness"].default_value)
            continue
        socket = _albedo_input(material)
        if socket is None:
            warnings.append(f"material '{material.name}' has no Diffuse, Principled or Glossy BSDF at its output: "
                            f"albedo {DEFAULT_ALBEDO[0]} assumed")
            continue
        color = _socket_color(material, socket, texel_uv, warnings)
        metallic = _principled_value(node, "Metallic", material, warnings)
        if metallic > 0.0:
            if getattr(node, "distribution", "GGX") != 'GGX':
                warnings.append(f"material '{material.name}': the Principled BSDF's {node.distribution} metal lobe "
                                "is shaded as single-scatter GGX")
            albedo[sel] = color * (1.0 - metallic)
            tint[sel] = color * metallic
            roughness[sel] = _principled_value(node, "Roughness", material, warnings)
        else:
            albedo[sel] = color
    return albedo.astype(np.float32), tint, roughness, warnings


def _principled_value(node, name, material, warnings) -> float:
    """A Principled BSDF's scalar input (0 for other nodes); a linked input uses its unlinked value."""
    if node is None or node.type != 'BSDF_PRINCIPLED' or name not in node.inputs:
        return 0.0
    socket = node.inputs[name]
    if socket.is_linked:
        warnings.append(f"material '{material.name}': a linked {name} uses its unlinked value")
    return float(np.clip(socket.default_value, 0.0, 1.0))


def _image_fingerprint(socket) -> list[float]:
    """Numbers that change when the image texture feeding a socket changes: path, size, file time,
    colour space, the UV map it reads, its extension and interpolation (where not the defaults,
    Repeat and Linear), and for an image edited in memory (painted, not saved) a crc
    of its pixels, so that every edit counts, not the first alone."""
    link = _live_link(socket)
    if link is None or link.from_node.type != 'TEX_IMAGE':
        return []
    node = link.from_node
    img = node.image
    if img is None:
        return [0.0]
    path = bpy.path.abspath(img.filepath_raw) if img.filepath_raw else ""
    mtime = os.path.getmtime(path) if path and os.path.isfile(path) else 0.0
    uv_map = _image_uv_map(None, node)
    vals = [float(zlib.crc32(img.name.encode() + path.encode())), float(img.size[0]), float(img.size[1]), mtime,
            float(img.is_dirty), float(img.packed_file.size if img.packed_file else 0),
            float(zlib.crc32(img.colorspace_settings.name.encode() + (uv_map or "").encode()))]
    if (node.extension, node.interpolation) != ('REPEAT', 'Linear'):  # the defaults keep the key they had
        vals.append(float(zlib.crc32(node.extension.encode() + node.interpolation.encode())))
    if img.is_dirty and img.size[0] and img.size[1]:
        vals.append(float(zlib.crc32(image_pixels(img).tobytes())))
    return vals


def material_signature(obj) -> np.ndarray:
    """The material state the bake depends on, as numbers, for the content hash."""
    vals = []
    for slot in obj.material_slots:
        node = _surface_bsdf(slot.material)
        if node is not None and node.type == 'BSDF_GLOSSY':
            vals += [2.0, *node.inputs["Color"].default_value[:3], node.inputs["Roughness"].default_value]
            vals += _image_fingerprint(node.inputs["Color"])
            continue
        socket = _albedo_input(slot.material)
        if socket is None:
            vals += [-1.0, -1.0, -1.0]
        else:
            vals += list(socket.default_value[:3]) + _image_fingerprint(socket)
            vals += [_principled_value(node, "Metallic", slot.material, []),
                     _principled_value(node, "Roughness", slot.material, [])]
    return np.array(vals, dtype=np.float64)


def environment_equirect(image) -> np.ndarray:
    """(H, W, 3) float32 equirect of a bpy Image, row 0 at the top (NBF's array convention)."""
    if image is None:
        raise InputError("no environment image: pick one in the NBF panel (scene.nbf.env_image)")
    try:
        px = image_pixels(image)
    except RuntimeError as e:
        raise InputError(f"environment '{image.name}' cannot be read: {e}") from e
    rgb = px[::-1, :, :3]
    if not image.is_float and image.colorspace_settings.name == 'sRGB':
        rgb = _srgb_to_linear(rgb.astype(np.float64))
    return np.ascontiguousarray(rgb, dtype=np.float32)
