//! DAP-Pose model modules, one file per PyTorch module file of python/dap/model/ with the
//! same name; struct and field names follow the torch module names, which are the weight
//! names (docs/DESIGN.md section 3). Eval mode only: BatchNorm folded at load, dropout off,
//! DTA selects by hard argmax.

pub mod bcf;
pub mod config;
pub mod dap_pose;
pub mod decoder;
pub mod dta;
pub mod gnss;
/// The camera-frame GNSS steps of the "gnss_step" prior (python: dap.geometry.GnssFrame).
pub mod gnss_frame;
pub mod inertial;
/// The strapdown ESKF and the "eskf" camera steps of the "gnss_step" prior (python: dap.ins).
pub mod ins;
pub mod motion_prior;
pub mod visual;

pub use bcf::{BcfOutput, BiLevelCrossModalFusion, Mlp};
pub use config::{CandidateShifts, Modalities, ModelConfig, IMU_PERIOD_NS, IMU_RATE_HZ};
pub use dap_pose::{DapPose, GnssBranch, NamedTensor, Output, Selection, Window, WindowAlignment};
pub use decoder::PoseDecoder;
pub use dta::{Alignment, DeepTemporalAlignment};
pub use gnss::GnssEncoder;
pub use inertial::InertialEncoder;
pub use visual::VisualEncoder;
