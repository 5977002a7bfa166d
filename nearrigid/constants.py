"""Tolerances and defaults shared by every module, in one place.

All tolerances are relative (to a mesh's mean edge length or mean face area) so that they mean the
same thing at any scale.
"""

#: A face whose area is below this fraction of the mesh's mean face area is degenerate: its
#: Sumner frame (Eq. 1-3) is near-singular and its deformation gradient is not trusted.
DEGENERATE_AREA_RTOL = 1e-8

#: Centroid distances (Geod) are clamped below at this fraction of their mean so that coincident
#: centroids never divide by zero in Eq. 4.
GEOD_FLOOR_RTOL = 1e-3

#: Harmonic-field threshold of Sec. 3.2: faces with value above it join the influence region.
HARMONIC_KEEP = 0.01

#: Safety cap on the Eq. 7 clustering iterations (the paper reports fewer than 10).
MAX_CLUSTER_ITERATIONS = 50

#: Safety cap on clustering / connectivity-split rounds (Sec. 3.3).
MAX_SPLIT_ROUNDS = 20

#: Integer scale for capacities handed to scipy's maximum_flow (it needs int32).
MAXFLOW_CAPACITY_SCALE = 100_000

#: Sec. 3.2 ends when no unblocked patch of ``stop_area`` is left, or after this many influence
#: regions in a row fall below ``stop_area`` (the paper stops at the first: one small pocket found
#: early then ends the search while large parts are unexplored).
STOP_PATIENCE = 40

#: Safety cap on influence regions tried in one pass of Sec. 3.2.
MAX_REGION_TRIES = 600

#: An influence region keeps the faces whose rotation stays within ``RIGID_SLACK * gamma`` of the
#: mean rotation of the faces within ``sqrt(stop_area * area)`` of the feature face (a physical
#: radius, so the test means the same on coarse and fine tessellations).
RIGID_SLACK = 1.25

#: Squared Frobenius differences of deformation gradients below this are round-off (float32
#: positions give ~1e-14) and count as zero in Eq. 4, so a rigid animation has no deformable face.
GRADIENT_NOISE = 1e-10

#: Parts left with less than this fraction of ``stop_area`` after clustering join a neighbour.
SMALL_PART_FRACTION = 0.25

#: Sec. 3.2 phase 2 rejects a region whose area / boundary length is below this fraction of
#: ``sqrt(stop_area * area)``: a ring along a joint, not a near-rigid piece of a bending tail.
BAND_THICKNESS = 0.5

#: Weight of the refinement's boundary term (``nearrigid.refine``), dimensionless: a cut of length
#: ``sqrt(area)`` costs as much as raising the squared rigidity error (per mille) by this much.
REFINE_LAMBDA = 0.5

#: Weight of the deformation factor in the refinement's boundary weight ``c_ij`` (Eq. 8 style).
REFINE_ALPHA = 0.5

#: How far a part may grow in one expansion sweep, as a fraction of ``sqrt(area)`` (``refine``
#: turns it into dual-graph rings: at least 1, at most 64).
REFINE_REACH = 0.05

#: Rounds of (rigid fits, expansion sweeps), and sweeps per round.
REFINE_MAX_ITERATIONS = 4
REFINE_MAX_SWEEPS = 2

#: A move is kept if it lowers the energy by more than this relative amount (round-off guard).
REFINE_RTOL = 1e-12

#: Parts (largest data term first) whose split is tried at each split step.
SPLIT_CANDIDATES = 4

#: Fit / binary-cut rounds inside a part being split.
SPLIT_ITERATIONS = 4

#: The split/merge search updates part moments from the last fully summed ones when at most this
#: fraction of the faces changed part (a sum over the changed faces' rows instead of all faces).
UPDATE_MOMENTS_FRACTION = 0.25

#: Refinement rounds after each split or merge (a full refinement follows the last step).
SPLIT_MERGE_STEP_ITERATIONS = 2

#: Default part count: a split is made if it lowers the refinement energy by more than this, a
#: merge if it raises it by less (the energy's data term is about the squared rigidity error).
SPLIT_MERGE_PART_COST = 0.5

#: ``parts=K``: split up to ``max(K, K0) + ceil(SPLIT_OVERSHOOT K)`` parts (``K0`` the start's), then
#: merge down to K; a start with ``K0 >= K + ceil(SPLIT_OVERSHOOT K)`` is merged down from K0. That
#: exception (session 10): horse K = 20 from K0 = 25 went up to 29 and back (13 settled moves, ~0.35
#: s of its ~4 s of CPU) for a pipeline error of 3.230 against 3.244 now; horse K = 10 (K0 = 25) and
#: lion K = 10 / 20 (K0 = 31) the same error. Merging down from K0 whenever it is above K + 20 %
#: (lion K = 30 from 31: 36 instead of 37) moved lion K = 30 from 3.101 to 3.133, above Dem
#: Bones' 3.106: the over-split there is kept.
SPLIT_OVERSHOOT = 0.2

#: ``max_error=E`` (``segment --max-error``): at most this many parts, and at least
#: ``MAX_ERROR_FACES_PER_PART`` coarse faces per part on average. A bound below what that many
#: parts reach is refused, naming the lowest error found. Horse-gallop reaches 2.46 at 30 parts.
MAX_ERROR_PARTS = 64
MAX_ERROR_FACES_PER_PART = 16

#: ``parts=K`` (``segment --parts``): at most this many parts, and at least
#: ``MIN_FACES_PER_PART`` faces per part on average on the mesh the search runs on (the coarse
#: one: ``min(faces, target_faces)``). The search's time grows with K (10k faces: 23 s CPU at
#: K = 64, 48 s at 128; 1000 parts took over 300 s); 256 joints is also what common game-engine
#: skins take, and a part of fewer than 16 faces is a few triangles whose rigid fit means little.
MAX_PARTS = 256
MIN_FACES_PER_PART = 16

#: ``max_error=E`` on the original mesh: coarse searches with the measured original / coarse
#: error ratio before the search goes on one part at a time (``pipeline.max_error``). The first
#: search already held in every case measured (horse-gallop E = 2.5, 3, 4; lion-poses 3.5, 4.5, 6;
#: the synthetic creature 1 - 8): it ends with more parts than needed, and merges on the original
#: mesh do the rest. A ratio made too small on purpose (0.3) takes a second search.
MAX_ERROR_ROUNDS = 3

#: ``parts=K``: moves (split one part, merge two others, settle) the fixed-K search evaluates at
#: most once the merges reach K, and the cheapest merges tried with each split
#: (``nearrigid.part_swap``). Rigidity error of the pipeline's result at K = 30 for 0 / 100 /
#: 250 / 500 trials: lion-poses 3.605 / 3.499 / 3.399 / 3.399 (the search ends by itself before
#: 500: no split is left whose swap pays), horse-gallop 2.464 / 2.418 / 2.418; K = 10 and 20 no
#: worse. A trial is about 0.07 s of CPU on a 3000-face coarse mesh (mostly the settling
#: refinement). Four merges per split instead of two: lion K = 30 3.519 at 100 trials.
#: Since the swaps are scored by the original mesh's error alone and their data term counts its
#: vertices (``split_merge``'s ``swap_weight``), lion-poses K = 30 with 8 / 10 / 12 merges per
#: split: 3.108 / 3.108 / 3.123 (default band, 4 rounds); 4 / 8 merges: 3.140 / 3.114 (2 rounds),
#: 500 trials instead of 250 at 4 merges: the same 3.140.
PART_SWAP_TRIALS = 250
PART_SWAP_MERGES = 8

#: ``nearrigid.part_swap`` with a score: a move whose score before the settling refinement is
#: more than this fraction above the current score is turned down unsettled. Over the 1,382
#: moves of horse-gallop and lion-poses at K = 10 / 20 / 30 (scored with the islands merged), the
#: 47 kept ones rose by at most 7.6 % before settling but one (10.4 %, horse K = 10, which then
#: lowered the score by 0.17 %); 8 % turns down 478 of them unsettled (horse K = 10 / 20: 205 /
#: 119 of 250, lion K = 10 / 20: 110 / 44; K = 30: none).
PART_SWAP_SCREEN = 0.08

#: ``nearrigid.part_swap`` ends once this many moves per part (``2 K``, at least two splits' merges)
#: in a row were turned down. Kept moves come in runs: within 250 trials at K = 10 / 20 / 30 the dry
#: spells before a kept move ran up to 73 / 73 / 98 moves on horse-gallop and 34 / 105 / 39 on
#: lion-poses, but only lion K = 30's (39) and horse K = 30's kept moves after one show in the
#: pipeline's error. That error with a fixed patience of 20 / 30 / 40 / 50 / none (250 trials): lion
#: K = 30 3.162 / 3.133 / 3.101 / 3.101 / 3.101, horse K = 30 2.422 (20 to 50) / 2.407, horse K = 10
#: / 20 and lion K = 10 / 20 the same to 0.0005 from 20 on (scripts/bench_results/patience-s10.md).
#: Per part, the moves on offer (a split of each part) set the length: 2 K gives every one of those
#: errors as a fixed 50 does, lion K = 30 a margin of 21 moves past its longest spell, and horse
#: K = 20 ends after 44 moves instead of 54.
PART_SWAP_PATIENCE = 2

#: Face areas closer than this fraction of the largest area count as equal when a boundary vertex
#: picks its part (:func:`nearrigid.rigidity.vertex_labels`): equal faces of a regular grid differ
#: by round-off, which must not decide, or the same mesh in other units gets other rigid fits.
AREA_TIE_RTOL = 1e-9

#: Weight of a seam face (one with a neighbour in another part) in the Sec. 5 per-part rotation
#: fit, against 1 for the others. Mean transfer error, % of the diagonal, for seam weights
#: 0 / 0.3 / 1 with the blended correction: bent jointed tube of the tests 0.66 / 0.61 / 0.99;
#: horse -> camel with every camel pose as the target's reference, the command's 37-part
#: segmentation 6.28 / 6.15 / 6.04, a 26-part one 4.93 / 5.00 / 5.15. 0.3 is the one setting
#: better than the paper's plain fit (weight 1, per-part rotations: 0.87, 6.11, 5.17) on the
#: tube and on the 26 parts, and 0.03 behind on the 37.
SEAM_FACE_WEIGHT = 0.3

#: Face -> vertex -> face averaging rounds that blend the Sec. 5 per-part rotations across part
#: boundaries (``nearrigid.transfer.smooth_rotations``). One round blends the seam faces and their
#: neighbours; with exact part rotations (seam weight 0) on the bent jointed tube: 0.66 %
#: against 0.71 % unblended, 0.67 % with 2 rounds, 0.72 % with 3.
ROTATION_BLEND_STEPS = 1

#: Relative ridge added to the Gram matrix of a vertex's skinning weights (its trace / c times
#: this): two candidate joints that move identically in every frame make the system singular,
#: and the ridge then splits the weight between them instead of failing. 1e-9 moves a weight by
#: ~1e-9 where the system is well posed.
SKIN_RIDGE = 1e-9

#: Smooth-skin weights below this are left out of the joint-motion step (their pull on the fit is
#: below round-off, and the step divides by the weight).
SKIN_MIN_WEIGHT = 1e-6

#: Temporaries of the smooth-skin weight step, per chunk of vertices: bounds memory at any size.
SKIN_CHUNK_BYTES = 64 * 2**20

#: Joints a smooth-skin vertex's weights are solved over (its part and the nearest adjacent
#: parts), at least the 4 influences kept. Horse gallop, 31 parts, 8 iterations: 6 candidates
#: 1.664, 8 candidates 1.641, all adjacent parts (up to 21) no better, at 1.0x / 1.5x / 10x the time.
SKIN_CANDIDATES = 6

#: Weight / joint-motion alternations of the smooth skin (SSDR). Horse gallop, 31 parts, 6
#: candidates: the error falls 5.64 (rigid) -> 2.04 after 3, 1.76 after 6, 1.66 after 8; each
#: costs ~0.25 s there.
SKIN_ITERATIONS = 8

#: Vertices the smooth skin's alternations are fitted on at most (a fixed sample stratified by
#: part; then one weight solve of every vertex against the fitted motions): the joint motions
#: have a few hundred unknowns per frame, so a sample fixes them, and the cost of a million-face
#: skin follows the sample. Above the 17k-face horse's 8431 vertices, so its skin is the full fit.
#: The 1.08M-face horse (539k vertices, 25 joints): 1.443 with a 20k sample, 1.444 with 10k.
SKIN_FIT_VERTICES = 10_000

#: Vertices of every part the smooth skin's sample keeps at least (all of a smaller part).
SKIN_SAMPLE_PART_MIN = 200

#: A clip whose median edge length differs from the bind pose's by more than this fraction is in
#: other units and is scaled to the first clip's (pipeline/io/clips.py). Within one unit the
#: median edge ratio of a pose to the reference stays within 1.3e-3 (lion poses; horse gallop
#: 2e-5); horse-poses against horse-gallop (Sumner's units against the rescaled gallop): 1.677.
CLIP_SCALE_TOLERANCE = 0.01

#: Passes over all parts of the joint least-squares pose fit of a transfer through a posed source
#: (``nearrigid.transfer.posing``). Horse poses with pose k left out, horse-k as the target, from
#: the reference with vertex weights: 3 passes give 0.526 % mean / 0.817 % worst frame, 10 give
#: 0.517 / 0.811, 30 no better.
POSE_SWEEPS = 10

#: Source frames (spread evenly over the animation) tried as the seed of the pose fit of a
#: transfer through a posed source: the one whose parts fit the target best, part by part, is
#: posed. Horse poses with pose k left out (8 skin iterations): seeded 0.487 % mean / 0.906 %
#: worst frame, from the reference 0.563 / 1.235.
POSE_SEED_FRAMES = 16

#: ``correction="auto"`` of a transfer goes through the posed source when the posed source's
#: corresponding face centroids land within this fraction of the target's bounding-box diagonal
#: (RMS), else uses the Sec. 5 ``smooth`` correction. Measured: horse-poses with pose k left out
#: onto horse-k 0.18-0.44 %; horse -> the ten camel poses 2.9-3.2 % (other proportions, for which
#: the posed source measures worse than Sec. 5).
POSE_AUTO_RESIDUAL = 0.01

#: Pull of every part's rotation, in the pose fit of a transfer through a posed source, toward
#: the rotation its interior's normals give (Sec. 5's fit from the seed frame to the target),
#: relative to the part's own spread: per part ``... + POSE_NORMAL_PULL sum_p w_p |p - p_bar|^2
#: ||R - R_n||^2``. Positions alone let a part turn to absorb other proportions (horse -> camel
#: with horse-k left out of the source: parts 90-175 degrees off their normals' rotation, camel-03
#: at 50.6 %). Measured (RMS after a rigid alignment, % of the diagonal, mean / worst target /
#: worst frame), horse-k left out onto horse-k and onto camel-k: positions only, seeded by the
#: parts' Kabsch fits 0.490 / 0.659 / 0.870 and 11.35 / 50.59 / 68.82; started from the normals'
#: rotations, no pull 0.490 / 0.659 / 0.870 and 8.21 / 19.20 / 26.31; pull 0.1 0.481 / 0.653 /
#: 0.964 and 6.38 / 6.85 / 8.17 (Sec. 5 smooth 2.274 / 2.917 / 3.574 and 3.95 / 4.97 / 6.28).
#: With Sec. 5's own rotations (seam faces at 0.3) as the anchor: 0.1 0.478 / 6.55, 0.3 0.496 /
#: 6.33, 1 0.568 / 6.30 (means).
POSE_NORMAL_PULL = 0.1

#: SSDR alternations of the smooth skin a transfer poses its source with (``SKIN_ITERATIONS`` for
#: export). Horse poses with pose k left out (k = 1, 5, 9): 3 give 0.659 / 0.543 / 0.295 % mean,
#: 8 give 0.680 / 0.561 / 0.293, at under half the time.
POSE_SKIN_ITERATIONS = 3

#: Pull of a rotation-only joint's pivot toward the centre of its part's boundary with its
#: parent, per frame and vertex, against the squared relative rotation ``||R_p - R_k||^2``
#: (``nearrigid.rig.rotation_joints``): a hinge leaves a line of pivots that fit equally, and a
#: joint that hardly turns leaves the pivot undetermined; a relative turn of ~0.2 degrees RMS
#: weighs as much as the pull, so a moving joint's pivot is set by the motion. Horse-gallop, 24
#: parts, 5 sweeps: rigid 3.14 / 3.04 and smooth skin 1.90 / 1.80 at 1e-3 / 1e-5.
RIG_PIVOT_PULL = 1e-5

#: Sweeps (a Levenberg-Marquardt step of all rotations per frame, every joint's rotations, then
#: every pivot) of the rotation-only joint fit, at most, and the relative fall of the squared
#: error below which it stops. Horse-gallop, 24 parts (free 2.795): rigid 2.952 after 5 sweeps,
#: 2.941 after 10 with 2 steps each (3.5x the CPU); coordinate descent alone: 3.36 after 1
#: sweep, 3.14 after 5, 3.06 after 40. The smooth skin on top: 1.593 / 1.588.
RIG_SWEEPS = 5
RIG_TOLERANCE = 1e-4

#: The rotation-only joint fit works on a fixed seeded sample of at most this many vertices:
#: tens of joints are set by far fewer, and the fit holds (n, T, 3) arrays. The 1.08M-face horse
#: (539k vertices, 25 joints): rigid skin 2.663 at 50k, 2.664 at 20k, 2.667 at 10k (the fit ~5x faster).
RIG_FIT_VERTICES = 10_000

#: A pose is bilaterally symmetric (``nearrigid.rig.joint_names.mirror_plane``) when at least
#: MIRROR_MATCHED of its vertices have a vertex within MIRROR_TOLERANCE of the bounding-box
#: diagonal of their mirror image. Horse-gallop's reference pose: see the tests; a pose that is
#: not mirrored (a random blob) matches far fewer.
MIRROR_TOLERANCE = 0.01
MIRROR_MATCHED = 0.6

#: Vertices whose mirror images the symmetry plane is fitted and checked with, at most (a fixed
#: sample above it): a wrong candidate plane puts the images off the surface, where each
#: nearest-vertex query is slow (the 1.08M-face horse: ~100 s of CPU with all 539k vertices).
MIRROR_VERTICES = 20_000

#: Levenberg-Marquardt steps over all joint rotations of a frame at once that start every sweep
#: of the rotation-only joint fit (``nearrigid.rig.joint_newton``), and the damping factors
#: (times the normal matrix's diagonal) tried in turn until a step lowers the frame's error.
RIG_NEWTON_STEPS = 1
RIG_NEWTON_DAMPING = (1e-4, 1e-2, 1.0, 1e2)
#: ... solved on a fixed seeded sample of at most this many vertices (75 unknowns per frame for
#: 24 joints), each step kept only if it lowers the error over all vertices.
RIG_NEWTON_VERTICES = 3000

#: Original meshes of at least this many faces stream their frames through Eq. 1-4 on two
#: threads (``nearrigid.paper.pooling``); below, the threads' start-up and hand-over cost more
#: than they save (17k-face horse: 0.30 s on one thread).
PARALLEL_FRAME_FACES = 200_000

#: Meshes of at least this many counted vertices sum the rigidity error's residuals on two
#: threads (``nearrigid.rigidity``), half the parts each; below, a thread pool costs more than it saves.
PARALLEL_RESIDUAL_VERTICES = 100_000
