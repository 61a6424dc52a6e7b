"""DAP-Pose model: one paper module per file (docs/DESIGN.md section 3).

    visual.VisualEncoder            FlowNetS convs over stacked frame pairs
    inertial.InertialEncoder        1-D CNN over IMU windows
    gnss.GnssEncoder                Linear + sin/cos PE + causal TransformerEncoder
    dta.DeepTemporalAlignment       candidate-shift scoring (cosine or visual rotation) and selection
    bcf.BiLevelCrossModalFusion     bi-level causal cross-modal attention
    decoder.PoseDecoder             causal 1-D CNN -> (rx, ry, rz, tx, ty, tz)
    dap_pose.DAPPose                the assembled model; count_parameters
    layers                          the shared blocks (conv-norm-act, transformer layers, masks, PE)
"""

from .bcf import BiLevelCrossModalFusion
from .dap_pose import DAPPose, count_parameters, needs_gnss_cam, needs_gnss_cam_log_var, needs_pair_dt
from .decoder import PoseDecoder
from .dta import Alignment, DeepTemporalAlignment, cosine_similarity
from .gnss import GnssEncoder
from .inertial import InertialEncoder
from .layers import ConvNormAct, causal_mask, sinusoidal_position_encoding
from .visual import VisualEncoder, visual_feature_map_size

__all__ = [
    "Alignment",
    "BiLevelCrossModalFusion",
    "ConvNormAct",
    "DAPPose",
    "DeepTemporalAlignment",
    "GnssEncoder",
    "InertialEncoder",
    "PoseDecoder",
    "VisualEncoder",
    "causal_mask",
    "cosine_similarity",
    "count_parameters",
    "needs_gnss_cam",
    "needs_gnss_cam_log_var",
    "needs_pair_dt",
    "sinusoidal_position_encoding",
    "visual_feature_map_size",
]
