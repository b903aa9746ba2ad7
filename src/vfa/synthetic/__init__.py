"""The synthetic RGBD face world with ground truth (issue 3).

- :mod:`~vfa.synthetic.template`: MediaPipe's FACEMESH_TESSELATION (852 triangles) on
  MediaPipe's 3D landmarks of two packaged photos; vertex i = landmark i; metric head frame.
- :mod:`~vfa.synthetic.refine`: interpolating subdivision + bi-Laplacian smoothing
  (~2k / 10k / 50k vertices).
- :mod:`~vfa.synthetic.interior`: mouth cavity, teeth, eyeballs in sockets.
- :mod:`~vfa.synthetic.identity`: seeded shape and appearance variation, split by identity.
- :mod:`~vfa.synthetic.expressions`: blend fields, head pose, talking trajectories.
- :mod:`~vfa.synthetic.world`: :class:`SyntheticHead` (mesh, rig, render).
- :mod:`~vfa.synthetic.avatars`: remeshed / dense / stylised avatars with GT animation.
- :mod:`~vfa.synthetic.clips`: clips on disk (``vfa synth``).

Typical use::

    from vfa.synthetic import template_head, make_avatar, talking_trajectory
    head = template_head("astronaut", n_vertices=10000)
    mesh = head.mesh()                       # vfa.geometry.mesh.Mesh (face + interior)
    expr, pose = talking_trajectory(90, seed=0)
    av = make_avatar("remeshed")
    gt = av.animate(expr, pose)              # (T, V, 3) ground truth in the avatar's order
"""

from vfa.synthetic.avatars import AVATAR_KINDS, Avatar, make_avatar
from vfa.synthetic.clips import plan_clips, synthesize, write_clip
from vfa.synthetic.expressions import (EXPRESSION_RANGE, EXPRESSIONS, MOTION_CODE_NAMES,
                                            POSE_NAMES, ExpressionRig, TrajectoryConfig,
                                            motion_code, talking_trajectory)
from vfa.synthetic.identity import Identity, sample_identity
from vfa.synthetic.template import FaceTemplate, face_template
from vfa.synthetic.world import SyntheticHead, build_head, template_head

__all__ = [
    "AVATAR_KINDS", "Avatar", "make_avatar", "plan_clips", "synthesize", "write_clip",
    "EXPRESSION_RANGE", "EXPRESSIONS", "MOTION_CODE_NAMES", "POSE_NAMES", "motion_code", "ExpressionRig", "TrajectoryConfig",
    "talking_trajectory", "Identity", "sample_identity", "FaceTemplate", "face_template",
    "SyntheticHead", "build_head", "template_head",
]
