"""Scene.nbf and Object.nbf settings: the panel's, listed with their defaults in README.md, *Settings*."""
import bpy

from ..nbf_addon import limits
from .live import on_follow_camera, on_setting_change
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, PointerProperty,
                       StringProperty)

# Blender 5 warns about '//' paths unless a property declares it supports them; older versions
# have no such option (nor the warning).
_RELATIVE = ({'PATH_SUPPORTS_BLEND_RELATIVE'}
             if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties else set())

METHODS = [
    ("NEURAL", "Neural", "Neural basis: a 3x8x8 latent a texel, decoded by the scene's PCA basis plus a learned "
                         "residual (run Bake Neural Basis first)"),
    ("REFERENCE", "Reference", "Exact discrete integral of light x transport (exact, the slowest)"),
    ("PCA", "PCA", "Principal components of this scene's transport (Sloan 2003), Budget coefficients a texel"),
    ("SH", "Spherical Harmonics", "Spherical harmonics up to the order that fits the budget (low frequency)"),
    ("HAAR", "Haar Wavelets", "Non-linear Haar wavelets on the octahedral map, Budget/2 coefficients a texel"),
    ("HAAR_TPI", "Haar Triple Product", "Haar wavelets as a triple product (Ng et al. 2004): visibility and the "
                                        "BRDF slice truncated apart, Budget/4 coefficients each a texel"),
    ("SG", "Spherical Gaussians", "Isotropic spherical Gaussians fitted per texel, Budget/4 lobes a texel"),
]


class NBF_SceneSettings(bpy.types.PropertyGroup):
    # The sizes, epochs, budget and cores hold their bounds (limits) as soft limits
    # only: the UI's sliders stop there, but a value typed or set past them is kept, and the
    # operator that uses it refuses it by name ("Texture Size 5000: use 8 to 4096"), where hard
    # limits would clamp it without a word (docs/robustness.md).
    env_image: PointerProperty(name="Environment", type=bpy.types.Image,
                               description="Equirectangular HDR environment that lights the baked objects",
                               update=on_setting_change)
    rotation: FloatVectorProperty(name="Rotation", size=3, subtype='EULER', unit='ROTATION',
                                  description="Environment rotation, Euler XYZ: light from world direction d "
                                              "is the map's value at R d",
                                  update=on_setting_change)
    follow_camera: BoolProperty(name="Follow Camera", default=True, update=on_follow_camera,
                                description="Re-shade glossy highlights toward the scene camera once it stops "
                                            "moving in the viewport (renders always use the frame's camera)")
    texture_size: IntProperty(name="Texture Size", default=128, soft_min=limits.TEXTURE_SIZE[0],
                              soft_max=limits.TEXTURE_SIZE[1],
                              description="Texels per side of the baked textures")
    direction_res: IntProperty(name="Direction Resolution", default=32, soft_min=limits.DIRECTION_RES[0],
                               soft_max=limits.DIRECTION_RES[1], step=4,
                               description="Side of the octahedral map of each spherical function "
                                           "(a multiple of 4)")
    method: EnumProperty(name="Method", items=METHODS, default="REFERENCE",
                         description="How baked textures are shaded", update=on_setting_change)
    light_rotation: EnumProperty(
        name="Light Rotation", default="RESAMPLE", update=on_setting_change,
        items=[("RESAMPLE", "Encode Rotated Map", "Resample the environment under the rotation, then project it "
                                                  "(exact; the default)"),
               ("NETWORK", "Rotate Latent (R)", "Encode the environment once and rotate its latent with the rotation "
                                                "network R; its sun turns exactly (NEURAL only)")],
        description="How NEURAL's light follows the rotation")
    budget: IntProperty(name="Budget", default=192, soft_min=limits.BUDGET[0], soft_max=limits.BUDGET[1],
                        description="Floats per texel for the compressed methods (the paper's budget is 192)",
                        update=on_setting_change)
    train_epochs: IntProperty(name="Training Epochs", default=120, soft_min=limits.EPOCHS[0], soft_max=limits.EPOCHS[1],
                              description="Epochs of the per-scene fit (Train); more is slower and a little more "
                                          "accurate")
    glossy_core: IntProperty(name="Lobe Core", default=32, soft_min=limits.CORE[0], soft_max=limits.CORE[1],
                             description="NEURAL: directions of each glossy texel's reflection lobe kept exactly "
                                         "(their visibility bits, 32 a float). Sharp highlights on curved surfaces "
                                         "need them; 0 keeps none, for a faster camera move and relight. "
                                         "Applies at the next Train or Bake Neural Basis")
    sun_core: IntProperty(name="Sun Core", default=16, soft_min=limits.CORE[0], soft_max=limits.CORE[1],
                          update=on_setting_change,
                          description="NEURAL: the environment's brightest directions (its sun) integrated "
                                      "exactly from the baked visibility, for sharp sun shadows and highlights; "
                                      "the network integrates the rest. 0 integrates everything through the "
                                      "network (faster)")
    sun_shadows: EnumProperty(
        name="Sun Shadows", default="TRACED", update=on_setting_change,
        items=[("TRACED", "Traced", "Lights too compact for the direction cells (a sun, a few lamps) leave the "
                                    "environment map and are shaded at their true directions with shadow rays over "
                                    "each texel's footprint, as Cycles bakes them; while a rotation is dragged the "
                                    "cells stand in"),
               ("CELLS", "Direction Cells", "The whole environment goes through the direction cells: a sun casts "
                                            "its shadow from its cell's centre (faster, less exact)")],
        description="How compact bright lights cast their shadows")
    sun_visibility: EnumProperty(
        name="Sun Visibility", default="BITS", update=on_setting_change,
        items=[("BITS", "Baked Bits", "The Sun Core reads the bake's visibility bits at the sun (exact; "
                                      "direction resolution squared / 32 floats a texel more than the latent)"),
               ("DECODED", "From the Latent", "The Sun Core reads the visibility at the sun off each texel's "
                                              "decoded latent, snapped to lit or shadowed: nothing stored "
                                              "beyond the latent, a little less exact; its first shade "
                                              "decodes every direction once (about a second at 256² "
                                              "texels)")],
        description="NEURAL: where the Sun Core's visibility comes from")
    cache_dir: StringProperty(name="Cache", subtype='DIR_PATH', default="//nbf_cache/", options=_RELATIVE,
                              description="Where bakes are stored; '//' is beside the .blend "
                                          "(a temporary folder while the file is unsaved)")
    # status shown in the panel
    progress: FloatProperty(name="Progress", min=0.0, max=1.0, subtype='FACTOR', options={'SKIP_SAVE'})
    busy: StringProperty(name="Busy", options={'SKIP_SAVE'})
    last_report: StringProperty(name="Last result")
    last_notes: StringProperty(name="Last warnings", description="Warnings or the error of the last NBF operation")


class NBF_ObjectSettings(bpy.types.PropertyGroup):
    bake_file: StringProperty(name="Bake file", subtype='FILE_PATH', options=_RELATIVE,
                              description="Bake of this object's visibility and transport")
    content_hash: StringProperty(name="Content hash",
                                 description="Hash of geometry, materials and settings at bake time")
    uv_map: StringProperty(name="UV map", description="UV map the bake was rasterised in")
    model_file: StringProperty(name="Model", subtype='FILE_PATH', options=_RELATIVE,
                               description="Neural scene model of the diffuse texels (safetensors)")
    latent_file: StringProperty(name="Latents", subtype='FILE_PATH', options=_RELATIVE,
                                description="Latent texture of the diffuse texels (OpenEXR)")
    glossy_model_file: StringProperty(name="Glossy model", subtype='FILE_PATH', options=_RELATIVE,
                                      description="Neural scene model of the glossy texels (safetensors)")
    glossy_latent_file: StringProperty(name="Glossy latents", subtype='FILE_PATH', options=_RELATIVE,
                                       description="Latent texture of the glossy texels (OpenEXR)")


CLASSES = (NBF_SceneSettings, NBF_ObjectSettings)


def register_properties():
    bpy.types.Scene.nbf = PointerProperty(type=NBF_SceneSettings)
    bpy.types.Object.nbf = PointerProperty(type=NBF_ObjectSettings)


def unregister_properties():
    for owner in (bpy.types.Scene, bpy.types.Object):
        if hasattr(owner, "nbf"):
            del owner.nbf
