"""Structure from motion for one recorded walk, with pycolmap. The only package that calls pycolmap, so its API
changes touch these files alone; one module per step (features, matching, mapping, bridging, absolute pose),
all re-exported here so that callers say ``sfm.extract_features``.

Steps (each a function taking options, inputs and an output location):

1. :func:`extract_features` — frames imported in recording order (deterministic image ids), SIFT.
2. :func:`match_walk` — at most ``pairs_per_frame`` pairs per frame: a sequential window, a few long links and
   loop-closure pairs from retrieval (:mod:`mapper.retrieval`, bounded memory, non-maximum suppression along
   time), matched and geometrically verified in blocks (one progress bar).
3. :func:`reconstruct_walk` — ONE model of the whole walk:

   * the initial pair is chosen, not left to COLMAP's "most inliers" rule: on a walk that rule picks the
     fastest, blurriest motion over a planar poster and the model never recovers (hololens-000: ATE 0.83 m
     on frames 3-60 against 0.02 m from a well-conditioned pair). We score verified pairs by inliers and
     triangulation angle, among pairs COLMAP itself judged non-planar and non-panoramic (CALIBRATED);
   * incremental mapping grows one fragment at a time (``multiple_models`` off); when it stops, the next
     fragment starts from the best pair among the frames left, with a margin of frames already mapped so
     that fragments overlap;
   * fragments are bridged by a robust Sim3 from 3-D point correspondences (shared images and verified
     matches across fragments), their poses joined in one frame, every point re-triangulated from the
     database's verified matches (loop pairs join the two passes here), then bundle-adjusted globally;
   * frames that still cannot be registered are reported with their counts, never dropped silently.
"""

from __future__ import annotations

from mapper.errors import ReconstructionError  # noqa: F401  (what SfM raises)
from mapper.sfm.bridging import (  # noqa: F401
    Placement, adjust_globally, merge_fragments, place_fragments, triangulate_and_adjust,
)
from mapper.sfm.features import (  # noqa: F401
    QueryFeatureExtractor, extract_features, feature_counts, read_descriptors, read_keypoints, sift_frames,
)
from mapper.sfm.mapping import (  # noqa: F401
    PYCOLMAP_RELAXATIONS, FragmentRun, InitLimits, SegmentRecord, choose_initial_pair, fallback_levels,
    fallback_warning, geometry_name, initial_pair_of, initialisation_diagnosis, map_fragment, map_fragments,
    map_segment, median_point_angle, reconstruct_walk,
)
from mapper.sfm.segments import plan_segments, run_tasks  # noqa: F401
from mapper.sfm.matching import (  # noqa: F401
    DatabaseDescriptors, PairStat, match_walk, measure_triangulation_angles, pair_budget, read_pair_stats,
    sequential_pairs,
)
from mapper.sfm.model import (  # noqa: F401
    apply_sim3, distinct_descriptors, export_ply, model_figures, point_map, read_model, registered_keyframes, track_medoid,
    track_medoids, versions,
    world_from_cam_poses, write_model,
)
from mapper.sfm.options import (  # noqa: F401
    CALIBRATED, UNCALIBRATED, SfmOptions, lmap_pipeline_basics, pipeline_options,
)
from mapper.sfm.pose import (  # noqa: F401
    AbsolutePose, FullPointIndex, estimate_absolute_pose, full_point_index, project_to_image,
)
from mapper.sfm.register import (  # noqa: F401
    RegistrationOptions, RegistrationReport, neighbour_keyframes, register_frames,
)
from mapper.sfm.records import (  # noqa: F401
    Fragment, InitialisationError, SfmReport, UnregisteredFrame,
)
from mapper.sfm.site import (  # noqa: F401
    SiteJoin, SiteOptions, SitePart, join_walks, match_across_walks, site_database,
)
from mapper.sfm.tracked import write_tracked_features, write_tracked_matches  # noqa: F401
from mapper.sfm.triangulate import (  # noqa: F401
    TriangulationReport, triangulate_registered,
)
