"""Synthetic stereo worlds written in the exact on-disk layouts of Scene Flow, DrivingStereo and KITTI 2015.

No real dataset can be downloaded here, so demos and tests train on scenes rendered by this module and read
back, unchanged, by :mod:`esnet.data.datasets`. ``generate(kind, root, pairs, seed)`` writes one dataset.

Rendering (exact, vectorised). A scene is a list of surfaces. Each surface has a disparity that is affine in
left-image coordinates, ``d = a*x + b*y + c`` (pixels; ``|a| < 0.5``), a shape (polygon, ellipse, skyline
profile, half plane or everything) and a texture defined in left-image coordinates. A view with offset
``t`` (0 = left, 1 = right) sees, at column ``x`` of row ``y``, the surface point whose left position ``xl``
solves ``xl - t*d(xl, y) = x``, i.e. ``xl = (x + t*(b*y + c)) / (1 - t*a)``. Both views are rendered by
sampling each surface there and keeping, per pixel, the largest disparity (nearest surface; a z-buffer), so
occlusions are true ones. Occlusion ground truth is computed analytically at the exact sub-pixel position:
a left pixel at ``x`` with disparity ``d`` is *visible* in the right view iff ``x - d >= 0`` and no surface
at right position ``x - d`` has a disparity above ``d + 0.01`` (symmetrically for right pixels, with
``x + d <= W - 1``). Pixels that leave the other image are labelled occluded (255) too: they have no match.

Kinds:

- ``sceneflow``: flying textured polygons/ellipses/rods on random slanted planes in front of a slanted
  textured background plane, disparities up to ~150 px at 960 px width (scaled with width); dense PFM ground
  truth for both views; finalpass = cleanpass + per-view gain/bias/vignetting/noise. FlyingThings3D TRAIN/A
  gets most training pairs, Monkaa (fewer, larger, weaker-textured objects) and Driving (a road scene) a
  tenth each; test pairs go to FlyingThings3D TEST/A.
- ``drivingstereo`` / ``kitti2015``: road geometry. A ground plane with ``d = k*(y - y_h)`` (zero at the
  horizon ``y_h``, ``k = baseline / camera height``), side building walls (vertical planes, disparity linear
  in x, meeting the road along their base line), upright fronto-parallel obstacles (cars, poles,
  pedestrians) standing on the road (constant disparity equal to the road's at their base row), a far
  skyline layer at 1-5 px and sky at 0 px. Images carry photometric differences between the views.
  DrivingStereo ground truth is dense-ish: sky, the far layer and anything beyond ~the LiDAR range
  (``d < 0.004*W``) are invalid, rows more than 0.1*H above the horizon are invalid, 8% random drop-outs.
  KITTI ground truth is sparse LiDAR-like: 64 beam scanlines (thicker lower down, as accumulated scans
  are), 15% drop-outs, none above the top beam (about 0.07*H above the horizon), dense on cars (KITTI fits
  CAD models there); typically ~20-30% of the pixels. Occluded pixels keep their LiDAR ground truth in
  ``disp_occ_0``/``*-disparity-map`` and are removed in ``disp_noc_0``.

Side folders (ours, not in the real datasets), uint8 0/255 with 255 = pixel not visible in the other view:
Scene Flow ``occlusion/`` (``frames_*pass`` -> ``occlusion``, same relative path, left and right views),
DrivingStereo ``{split}-occlusion-map/<seq>/<stem>.png``, KITTI ``training/occlusion_0/NNNNNN_10.png``.
``synthetic.json`` at the root records kind, pairs, test_pairs, seed, size and generator version.

Determinism: every pair draws from ``numpy.random.default_rng((seed, kind, split, subset, index))`` and no
output depends on time or scheduling, so the same arguments give byte-identical files whether the pairs are
rendered serially or in a process pool.

Modules, in dependency order: ``shapes`` (surface outlines), ``textures`` (noise, colour helpers and
painters), ``rendering`` (surfaces, z-buffer, texture atlas, shading), ``scenes`` (flying and road scene
builders), ``pairs`` (camera model, ground-truth masks, ``make_pair``), ``layouts`` (each kind's on-disk
layout, the manifest) and ``pool`` (parallel generation, ``generate``).
"""

from esnet.data.kinds import DEFAULT_SIZES, GENERATOR_VERSION
from esnet.data.kinds import SYNTHETIC_KINDS as KINDS
from esnet.data.synthetic.pairs import make_pair
from esnet.data.synthetic.pool import generate

__all__ = ["DEFAULT_SIZES", "GENERATOR_VERSION", "KINDS", "generate", "make_pair"]
