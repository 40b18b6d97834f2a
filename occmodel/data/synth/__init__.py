"""Synthetic nuScenes v1.0-mini + Occ3D-nuScenes dataset: procedural streets seen by a 32-beam
LIDAR_TOP (20 Hz) and nuScenes' six cameras, with Occ3D labels and masks made from the same geometry.

    from occmodel.data.synth import generate
    root = generate("out/synth", scenes=10, frames=20, seed=0)   # new or empty folder

Layout written (exactly the real one)::

    v1.0-mini/{log,scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,map,...}.json
    samples/CAM_*/<logfile>__CAM_*__<us>.jpg               six cameras, 1600x900, JPEG quality 90
    samples/LIDAR_TOP/<logfile>__LIDAR_TOP__<us>.pcd.bin   float32 (N,5) x,y,z,intensity,ring (sensor frame)
    sweeps/LIDAR_TOP/<logfile>__LIDAR_TOP__<us>.pcd.bin    the nine 20 Hz sweeps between two keyframes
    gts/<scene>/<sample_token>/labels.npz                  semantics, mask_lidar, mask_camera (uint8 200x200x16)
    openocc_v2/<scene>/<sample_token>/labels.npz           OpenOcc v2 semantics (uint8) and flow (float32 200x200x16x2)
    annotations.json                                       Occ3D train_split / val_split / scene_infos

Conventions worth knowing when reading it:
- map.json holds one record per location with its ``log_tokens`` (the devkit indexes ``map[0]`` while
  loading, so an empty table would not load) and ``filename: ""`` (no map raster ships);
  category/attribute/visibility/instance/sample_annotation hold the boxes (see boxes.py).
- annotations.json follows Occ3D: prev/next of a scene's first/last keyframe are ``"EOF"``, camera
  ``img_path`` is relative to the dataset root (the same path as the sample_data filename),
  ``timestamp`` and ``ego_pose`` are the LiDAR keyframe's.
- The rig is the real nuScenes keyframe's (rig.REAL_CAMERAS): the cameras fire in its order at its
  offsets (CAM_FRONT_LEFT 43 ms before the LiDAR keyframe ... CAM_BACK_LEFT 0.5 ms before), each
  image at its own timestamp with its own ego_pose; each scene has its own slightly different
  calibration. LiDAR sweeps are sample_data rows with is_key_frame false in one prev/next chain
  with the keyframes, each with its own ego_pose, linked to the next keyframe's sample as nuScenes
  does. Scenes sit at global offsets of hundreds of metres.
- Labels: the ground (z = 0) occupies layer k = 2 and takes the ground-map class at each column's
  centre; an object labels every voxel it intersects (exactly) except those wholly inside it
  (surfaces only, as Occ3D's accumulated LiDAR sees them); shared voxels go to the smaller
  class (see labels.PRIORITY). Of the static world (everything no box holds) only what some
  sensor measured stays: the keyframe's cameras and LiDAR, and the LiDAR 1 and 2 s before and
  after (frames.ACCUMULATE_S); boxed objects keep all their surfaces. The masks follow Occ3D's rules (occmodel.data.visibility):
  mask_lidar from the keyframe's returns inside the grid, mask_camera from all six cameras. Returns therefore land in a voxel of their class when nudged 5 cm
  further along their ray (a return sits on the surface, i.e. on the face between a free voxel
  and the object's); boundary voxels between two classes are the only misses.
- Image colours: every class has its own hue (materials.BASE_RGB / VARIANT_RGB), and
  materials.nearest_class maps a pixel back to a class independently of sun or shade.

Internal API (what the tests use): ``frames.scene(seed, scenes, frames, index)`` rebuilds a scene,
``frames.sweep(scene, k)`` its k-th LiDAR sweep with the class and object id each return hit, and
``frames.simulate(scene, k)`` the whole keyframe as written, ``frames.sweeps(scene, k)`` the sweeps
after it.

Modules: ``objects`` (what gets a box) and ``boxes`` (annotations, flow); ``layout`` (streets, objects, traffic) over ``roads``/``ground``/``models``/``primitives``;
``lidar`` and ``camera`` (sensors, via ``raycast``); ``labels`` (semantics and masks);
``plan``/``rig``/``tables`` (metadata and the JSON tables); ``frames`` (one keyframe);
``generate`` (files, worker processes, progress; keyframes are the unit of work, scene by scene).
"""

from occmodel.data.synth.generate import generate

GENERATOR_VERSION = 4  # bump when the output for a given seed changes, so caches regenerate (4: boxes and OpenOcc v2 flow; labels as 3)

__all__ = ["generate", "GENERATOR_VERSION"]
