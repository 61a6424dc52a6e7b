//! DAP-Pose inference runtime (see ../shared/DESIGN.md, kept in sync with `python/dap`).

pub mod pose;
