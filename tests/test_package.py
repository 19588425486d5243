"""The package: Blender's own extension tool accepts it, and the zip installs into a clean Blender."""
import os
import subprocess
import sys
import textwrap
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def blender_ext_tool():
    code = ("import bpy, os; print(os.path.join(bpy.utils.system_resource('SCRIPTS'), "
            "'addons_core', 'bl_pkg', 'cli', 'blender_ext.py'))")
    # the last line: bpy 5.3 logs its colour management config on stdout as it is imported
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip().splitlines()[-1]


def test_validate_build_and_install_into_a_clean_blender(tmp_path):
    tool = blender_ext_tool()
    r = subprocess.run([sys.executable, tool, "validate", ROOT], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([sys.executable, tool, "build", "--source-dir", ROOT, "--output-dir", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    (zip_path,) = tmp_path.glob("*.zip")
    names = zipfile.ZipFile(zip_path).namelist()
    assert "blender_manifest.toml" in names and "nbf_addon/sphere.py" in names
    assert not any(n.startswith(("tests/", ".venv/", "benchmarks/", "out/")) for n in names)
    script = textwrap.dedent(f"""
        import sys, bpy
        r = bpy.ops.extensions.package_install_files(filepath={str(zip_path)!r}, repo="user_default",
                                                     enable_on_install=True)
        assert r == {{'FINISHED'}}, r
        assert "torch" not in sys.modules, "registration imported torch"
        assert hasattr(bpy.context.scene, "nbf") and bpy.ops.nbf.bake_transport.poll() in (True, False)
        # Reload Scripts: the extension comes back registered once, its handlers once
        assert bpy.ops.script.reload() == {{'FINISHED'}}
        ours = [h for h in bpy.app.handlers.frame_change_post if h.__module__.endswith("operators.live")]
        assert len(ours) == 1 and hasattr(bpy.context.scene, "nbf"), ours
        # the installed one-click path, its training worker started from the extension's own folder
        import os
        bpy.ops.mesh.primitive_plane_add(size=4)
        plane = bpy.context.active_object
        bpy.ops.mesh.primitive_cube_add(size=1, location=(0, 0, 0.6))
        for o in bpy.context.scene.objects:
            o.select_set(o == plane)
        bpy.context.view_layer.objects.active = plane
        sc = bpy.context.scene
        sc.nbf.texture_size, sc.nbf.direction_res, sc.nbf.train_epochs = 8, 16, 2
        sc.nbf.cache_dir = {str(tmp_path / "cache")!r} + os.sep
        hdri = os.path.join(bpy.utils.system_resource('DATAFILES'), "studiolights", "world", "forest.exr")
        sc.nbf.env_image = bpy.data.images.load(hdri)
        assert bpy.ops.nbf.bake_neural_basis() == {{'FINISHED'}}, sc.nbf.last_report
        assert "NBF_" + plane.name in bpy.data.images and sc.nbf.method == 'NEURAL'
        sc.nbf.rotation = (0.0, 0.0, 0.0)  # the identity, then any other rotation: the live pass re-shades
        sc.nbf.rotation = (0.3, 0.1, 2.0)
        # training ran in the worker; shading is numpy only: no network (no R-net) runs in Blender
        assert "torch" not in sys.modules, "Blender's process imported torch"
        print("installed-ok")
    """)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    env.pop("PYTHONPATH", None)
    # run outside the repository, so only the installed copy of nbf_addon can be found
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=str(tmp_path))
    assert "installed-ok" in r.stdout, r.stdout + r.stderr
