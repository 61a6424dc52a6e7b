//! [`Source`]: either input kind, MCAP recording or KITTI sequence folder, behind one type.

use std::path::Path;

use super::{Event, InputResult, KittiOptions, KittiSource, McapSource, TopicOptions};

/// Either input kind behind one type: `open` picks MCAP for a file, a KITTI sequence for a
/// directory (`ROOT/sequences/XX`).
#[allow(clippy::large_enum_variant)] // one value per run
pub enum Source {
    Mcap(McapSource),
    Kitti(KittiSource),
}

impl Source {
    /// Open `path`: a file is read as MCAP with `topics`; a directory as a KITTI sequence
    /// folder with `kitti` options.
    pub fn open(path: &Path, topics: &TopicOptions, kitti: &KittiOptions) -> InputResult<Self> {
        if path.is_dir() {
            Ok(Source::Kitti(KittiSource::open_sequence_dir(path, kitti)?))
        } else {
            Ok(Source::Mcap(McapSource::open(path, topics)?))
        }
    }

    /// The events in order. The iterator stops after the first error it yields.
    pub fn events(&self) -> Box<dyn Iterator<Item = InputResult<Event>> + '_> {
        match self {
            Source::Mcap(s) => Box::new(s.events()),
            Source::Kitti(s) => Box::new(s.events()),
        }
    }

    /// A one-line description (file, topics or sequence).
    pub fn describe(&self) -> String {
        match self {
            Source::Mcap(s) => s.describe(),
            Source::Kitti(s) => s.describe(),
        }
    }
}
