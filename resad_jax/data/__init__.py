"""NAVSIM / OpenScene data: reader (navsim.py), writer (writer.py), `Scene` (scene.py), features.

See resad_jax/data/README.md. Import the reader as `from resad_jax.data.navsim import SceneLoader`.
"""

from resad_jax.data.scene import Annotations, Camera, Frame, Scene, SceneMetadata

__all__ = ["Annotations", "Camera", "Frame", "Scene", "SceneMetadata"]
