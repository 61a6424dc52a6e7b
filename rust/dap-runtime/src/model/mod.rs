//! DAP-Pose model modules, one file per PyTorch module file of python/dap/model/ with the
//! same name; struct and field names follow the torch module names, which are the weight
//! names (DESIGN.md section 3). Eval mode only: BatchNorm folded at load, dropout off,
//! DTA selects by hard argmax.

pub mod bcf;
pub mod config;
pub mod dap_pose;
pub mod decoder;
pub mod dta;
pub mod gnss;
pub mod inertial;
pub mod motion_prior;
pub mod visual;

pub use bcf::{BcfOutput, BiLevelCrossModalFusion, Mlp};
pub use config::{Modalities, ModelConfig};
pub use dap_pose::{Alignment, DapPose, NamedTensor, Output};
pub use decoder::PoseDecoder;
pub use dta::{DeepTemporalAlignment, DtaOutput};
pub use gnss::GnssEncoder;
pub use inertial::InertialEncoder;
pub use visual::VisualEncoder;
