# Parameters of the g2sr mapping node (g2sr_ros/node.py). Every field of g2sr_ros.node_config.NodeConfig
# is here with its default. Use:  g2sr-node --ros-args --params-file config/g2sr.yaml
# Values marked [restart] are read once at start-up; the node refuses to change them at runtime.
g2sr:
  ros__parameters:
    # ---------------------------------------------------------------- inputs
    # Topics (relative, remap them): image, camera_info, pose. E.g.
    #   --ros-args -r image:=/camera/color/image_raw -r camera_info:=/camera/color/camera_info -r pose:=/odom
    image_transport: raw          # [restart] raw: sensor_msgs/Image on 'image'; compressed: sensor_msgs/CompressedImage
                                  #   on 'image' (remap it to e.g. /camera/image_raw/compressed)
    pose_type: pose               # [restart] pose: geometry_msgs/PoseStamped; odometry: nav_msgs/Odometry
                                  #   (their header.frame_id must be world_frame: Odometry in 'odom' needs world_frame: odom)
    # The camera's optical frame (x right, y down, z forward) in the frame the pose messages describe:
    # x y z (metres) qx qy qz qw. Identity when 'pose' already is the optical frame's pose in 'map'.
    # Example, body frame x-forward/z-up with the camera looking forward: [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
    # (floats throughout: rcl refuses a list that mixes integers and floats)
    T_pose_camera: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    input_qos: sensor_data        # [restart] sensor_data (best effort) | reliable | system_default
    input_qos_depth: 10           # [restart] subscription history depth (1..10000); raise it on a loaded machine: a full queue
                                  #   overwrites frames the node has not taken yet; DDS reports no loss, the node counts
                                  #   them from the sequence-number gaps (drop_image_lost etc. in /diagnostics)
    world_frame: map              # [restart] frame of ~/splats, ~/map_splats, ~/mesh (REP 105); poses must be in it (others dropped, counted)
    camera_frame: ""              # optical frame of ~/depth: "" = the image's header.frame_id, and an image whose camera_info has
                                  #   another frame_id is dropped (another camera's intrinsics; counted); set it when the two
                                  #   publishers name the one camera differently, or neither names it

    # ---------------------------------------------------------------- synchronisation and poses
    sync_slop_s: 0.02             # image and camera_info pair when their stamps differ by at most this
    sync_timeout_s: 1.0           # an image (or camera_info) without a partner after this long is dropped, counted
    sync_warn_after_s: 5.0        # warn (naming topics and counts) after this long without a synchronized frame
    pose_history_s: 10.0          # poses kept for interpolation; image stamps jumping back by more than this, or twice by more than 1 s (or sync_timeout_s), restart sync
    pose_tolerance_s: 0.005       # a frame this close outside the buffered poses uses the end pose (no extrapolation)
    pose_max_gap_s: 0.5           # bracketing poses farther apart than this are not interpolated (frame dropped)
    pose_wait_s: 1.0              # a frame newer than the latest pose waits this long for the next pose

    # ---------------------------------------------------------------- keyframes and worker
    keyframe_min_translation_m: 0.05  # new keyframe when the camera moved at least this far ...
    keyframe_min_rotation_deg: 5.0    # ... or turned at least this much since the last keyframe (0 disables one test)
    window_size: 2                # keyframes per reconstruction: 2 or 3 (the oldest is the reference view)
    queue_size: 2                 # [restart] windows waiting for the worker; beyond it the oldest is dropped, counted
    map_while_compiling: true     # compile the kernels in a background thread (at start and after a rebuild; ~4 s
                                  # loading them from the kernel store, minutes the first time on a 2-core CPU) and
                                  # reconstruct uncompiled meanwhile, slower; false: windows wait (queue, then drop)

    # ---------------------------------------------------------------- reconstruction (g2sr_core.pipeline)
    detector: learned             # learned (shipped weights) | grid (no weights, classical baseline)
    weights_path: ""              # detector weights; "" = the package's default (g2sr_core/weights/detector_s8_t4.pt, 78 k parameters); its detector_s8_t4_large.pt: 4x the parameters, 2.7x the detect time in float32, the same replay accuracy (README)
    block_size: 8                 # detector block size s (pixels, 2..64): one set of splats per s x s block
    splats_per_block: 4           # detector splats per block T (1..s², a splat per pixel at most)
    flow_preset: medium           # OpenCV DIS optical-flow preset: ultrafast | fast | medium
    flow_finest_scale: -1         # DIS finest pyramid level: -1 = the preset's (medium: 1 = half resolution); 0 = full resolution, more accurate, ~3x the flow time
    fb_threshold_px: 3.0          # forward-backward flow check: tracks returning farther than this are rejected
    border_margin_px: 8.0         # tracks with a sigma point this close to an image border are rejected (DIS flow is biased there)
    three_view_mode: pairs        # window_size 3 only: pairs ((1,2) + (2,3), measured better) | joint (reference tracked into both)
    detector_bf16: true           # learned detector in bfloat16 on CPUs with native bf16 (AVX512-BF16/AMX; ~2x faster); float32 elsewhere
    device: cpu                   # [restart] cpu | cuda | cuda:N

    # ---------------------------------------------------------------- outputs and memory bounds
    publish_depth: true           # ~/depth (32FC1 m, NaN = empty) and ~/depth/camera_info at each reference keyframe
    max_map_splats: 500000        # ~/map_splats keeps at most this many splats ...
    map_drop_policy: oldest       # ... dropping the oldest or those farthest from the latest camera (farthest)
    map_period_s: 2.0             # ~/map_splats (reliable, transient_local) is republished at most this often
    mesh_enabled: true            # fuse rendered depth into a TSDF and publish ~/mesh
    mesh_period_s: 2.0            # ~/mesh (MarkerArray, reliable, transient_local) at most this often
    mesh_block_size_m: 1.0        # one TRIANGLE_LIST marker per cube of this size (>= tsdf_voxel_size_m and >= 0.0191 m); vanished cubes get DELETE
    max_triangles: 200000         # total triangles in ~/mesh; a bigger mesh is coarsened to fit
    tsdf_voxel_size_m: 0.02       # TSDF voxel edge (changing any tsdf_* at runtime starts a new, empty volume)
    tsdf_sdf_trunc_m: 0.08        # TSDF truncation distance (>= voxel size)
    tsdf_max_depth_m: 5.0         # depth beyond this is not fused
    tsdf_clear_radius_m: 8.0      # fuse and keep TSDF blocks only within this radius of the camera; 0 = never clear
    diagnostics_period_s: 1.0     # /diagnostics (rates, drops by reason, queue depth, latency, splat counts)
    output_dir: g2sr_output       # ~/save writes g2sr_splats_<time>.ply (3DGS) and g2sr_mesh_<time>.ply here
