"""The N-panel: 3D View > Sidebar > NBF."""
import os
import re

import bpy


class NBF_PT_main(bpy.types.Panel):
    bl_idname = "NBF_PT_main"
    bl_label = "Neural Basis Functions"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "NBF"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.nbf
        col = layout.column()
        col.template_ID(settings, "env_image", open="image.open", text="Environment")
        col.prop(settings, "rotation")
        col.prop(settings, "method")
        if settings.method not in ('REFERENCE', 'NEURAL'):  # NEURAL's latent is always 192 floats
            col.prop(settings, "budget")
        col.prop(settings, "sun_shadows")
        if settings.method == 'NEURAL':
            col.prop(settings, "light_rotation")
            if settings.sun_shadows == 'CELLS':  # a traced sun leaves no sun in the map for a core
                col.prop(settings, "sun_core")
                if settings.sun_core:
                    col.prop(settings, "sun_visibility")
        col.prop(settings, "follow_camera")
        col.separator()
        col.prop(settings, "texture_size")
        col.prop(settings, "direction_res")
        col.prop(settings, "train_epochs")
        col.prop(settings, "glossy_core")
        col.prop(settings, "cache_dir")
        col.separator()
        col.operator("nbf.bake_neural_basis", icon='RENDER_STILL')
        row = col.row(align=True)
        row.operator("nbf.bake_transport")
        row.operator("nbf.train")
        row = col.row(align=True)
        row.operator("nbf.encode")
        row.operator("nbf.shade")
        row = col.row(align=True)
        row.operator("nbf.bake_transport", text="Force Re-bake", icon='FILE_REFRESH').force = True
        row.operator("nbf.show_own_material", icon='MATERIAL')
        if settings.busy:
            box = col.box()
            box.label(text=settings.busy, icon='TIME')
            box.prop(settings, "progress", text="Progress", slider=True)
        if settings.last_report:
            box = col.box()
            for line in settings.last_report.split("; "):
                box.label(text=line)
        if settings.last_notes:
            box = col.box()
            for line in settings.last_notes.split("; "):
                box.label(text=line, icon='ERROR')
        obj = context.active_object
        if obj is not None and obj.type == 'MESH' and hasattr(obj, "nbf"):
            col.separator()
            problem = bake_problem(obj)
            if problem:
                col.label(text=f"{obj.name}: {problem}", icon='ERROR')
                return
            steps = [name for name, done in (("baked", obj.nbf.bake_file), ("trained", obj.nbf.model_file
                                                                               or obj.nbf.glossy_model_file),
                                             ("encoded", obj.nbf.latent_file or obj.nbf.glossy_latent_file)) if done]
            col.label(text=f"{obj.name}: " + (", ".join(steps) if steps else "not baked"),
                      icon='CHECKMARK' if steps else 'INFO')


def bake_problem(obj) -> str:
    """Why the object's bake link does not hold, cheaply enough for a panel draw ("" when it
    does): the object is linked (its bake, material and settings are the library's, and the
    operators refuse it), its file is gone, or it is another object's (a duplicate copies its
    settings)."""
    from ..operators import common

    if obj.library is not None or obj.override_library is not None:  # what the operators refuse (selected_meshes)
        what = "linked from a library" if obj.library is not None else "a library override"
        return f"{what}: bake and shade it in its own file, or make it local"
    if not obj.nbf.bake_file:
        return ""
    path = common.resolve(obj.nbf.bake_file)
    if not os.path.isfile(path):
        return "its bake file is missing: Bake Transport"
    stem = os.path.basename(path).removesuffix(".nbfbake.npz")
    owner = bpy.data.objects.get(stem)
    if owner is None and re.fullmatch(r".+-[0-9a-f]{8}", stem):
        # a name that is no safe file name ("Rock A") has a hashed stem (common.object_stem): its
        # owner is among the objects that share the link
        owner = next((o for o in bpy.data.objects if o != obj and o.nbf.bake_file == obj.nbf.bake_file
                      and common.object_stem(o) == stem), None)
    if owner is not None and owner != obj and owner.nbf.bake_file == obj.nbf.bake_file:
        return f"shares '{owner.name}''s bake (a copy): Bake Transport bakes its own"
    return ""


CLASSES = (NBF_PT_main,)
