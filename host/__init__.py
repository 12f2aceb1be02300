"""patchcl: bicubic patches rendered by Catmull subdivision in OpenCL.

    scene = patchcl.load_scene("scenes/teapot.json")
    result = patchcl.render(scene, patchcl.RenderOptions(aovs=("normal",)))
    patchcl.write_image("teapot.exr", result)
"""
__version__ = "0.1.0"

from .options import RenderOptions
from .scene import Scene, SceneError, SceneWarning, load_scene, scene_from_dict
from .render import RenderError, Renderer, RenderResult, RenderStats, RenderWarning, release_buffers, render
from .output import write_image

__all__ = ["RenderOptions", "Scene", "SceneError", "SceneWarning", "load_scene", "scene_from_dict",
           "RenderError", "Renderer", "RenderResult", "RenderStats", "RenderWarning", "release_buffers", "render",
           "write_image"]
