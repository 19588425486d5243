"""nbf.train, nbf.encode and nbf.bake_neural_basis: registered for the public API, not yet usable.

The neural networks (issue #3) and the latent textures (issue #4) have not landed. Until they do
these operators are greyed out with the reason as their tooltip, and calling them from Python
raises bpy's usual "poll() failed" RuntimeError carrying the same message. They never pretend to
have run.
"""
import bpy

UNAVAILABLE = "Neural training and encoding are not in this version yet: use Bake Transport, then Shade (REFERENCE)"


class _Unavailable:
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        cls.poll_message_set(UNAVAILABLE)
        return False

    def execute(self, context):  # pragma: no cover - poll() is False
        self.report({'ERROR'}, UNAVAILABLE)
        return {'CANCELLED'}


class NBF_OT_train(_Unavailable, bpy.types.Operator):
    """Train or fine-tune the neural networks on the baked functions (not in this version yet)"""

    bl_idname = "nbf.train"
    bl_label = "Train"


class NBF_OT_encode(_Unavailable, bpy.types.Operator):
    """Write the latent textures (not in this version yet)"""

    bl_idname = "nbf.encode"
    bl_label = "Encode"


class NBF_OT_bake_neural_basis(_Unavailable, bpy.types.Operator):
    """Bake, train, encode and shade in one click (not in this version yet)"""

    bl_idname = "nbf.bake_neural_basis"
    bl_label = "Bake Neural Basis"


CLASSES = (NBF_OT_train, NBF_OT_encode, NBF_OT_bake_neural_basis)
