//! MCAP recordings with ROS 2 (CDR) messages as an event source.
//!
//! The file is memory-mapped; messages are streamed through the `mcap` crate's indexed
//! reader in log-time order (chunk indexes of the summary section; zstd, lz4 or
//! uncompressed chunks), so at most the chunks that overlap in time are decompressed at once
//! and no message list is built. A file with a summary but no chunk index (unchunked
//! messages) is read linearly, and then its messages must already be in log-time order.
//!
//! Resident memory does not grow with the recording: the mapped pages of the summary are
//! released once it is parsed, and those of each chunk once the indexed reader has its
//! decompressed copy (the linear reader releases what lies behind its read position), so a
//! long recording keeps about one chunk of the file resident instead of every page read
//! (docs/RELIABILITY.md, "Memory on long streams").
//!
//! Topics: one per kind, auto-detected by schema name when the user gives none and exactly
//! one channel has a matching type (image: sensor_msgs/msg/Image or CompressedImage; imu:
//! sensor_msgs/msg/Imu; gnss: sensor_msgs/msg/NavSatFix; the ROS 1 style names without
//! "/msg/" are accepted too). Camera and IMU are required, GNSS optional. Stamps are the
//! header stamps (the log time when a header stamp is zero).

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};

use super::cdr::{self, CdrError};
use super::mcap_linear::{chunk_records, peak_overlap, record_at, LinearReader, Mapped, CHUNK_LIMIT};
use super::{Event, GnssCovariance, ImageEncoding, InputError, InputResult};

/// The longest record (compressed or decompressed chunk, message) accepted.
pub const RECORD_LIMIT: usize = CHUNK_LIMIT;

/// The most decompressed chunk data the indexed reader may hold at once (chunks whose time
/// ranges overlap are merged in memory): bounds memory on files whose index claims
/// many large overlapping chunks.
pub const OVERLAP_LIMIT: u64 = 3 * CHUNK_LIMIT as u64;

/// User-chosen topics; `None` = auto-detect (GNSS: use it when exactly one exists).
#[derive(Clone, Debug, Default)]
pub struct TopicOptions {
    pub image: Option<String>,
    pub imu: Option<String>,
    pub gnss: Option<String>,
}

/// One channel of the file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    /// Schema name, e.g. "sensor_msgs/msg/Imu" ("" when the channel has no schema).
    pub schema: String,
    /// Message encoding, e.g. "cdr".
    pub message_encoding: String,
    /// From the summary statistics, when present.
    pub message_count: Option<u64>,
}

/// The message types the runtime decodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MessageType {
    Image,
    CompressedImage,
    Imu,
    NavSatFix,
}

impl MessageType {
    /// Recognise a schema name ("sensor_msgs/msg/Imu" or "sensor_msgs/Imu").
    pub fn from_schema(name: &str) -> Option<Self> {
        match name.replace("/msg/", "/").as_str() {
            "sensor_msgs/Image" => Some(Self::Image),
            "sensor_msgs/CompressedImage" => Some(Self::CompressedImage),
            "sensor_msgs/Imu" => Some(Self::Imu),
            "sensor_msgs/NavSatFix" => Some(Self::NavSatFix),
            _ => None,
        }
    }
}

/// The topics in use and their message types.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SelectedTopics {
    pub image: String,
    pub image_type: MessageType,
    pub imu: String,
    pub gnss: Option<String>,
}

/// An opened MCAP recording.
pub struct McapSource {
    path: PathBuf,
    mmap: Mapped,
    summary: mcap::Summary,
    channels: Vec<ChannelInfo>,
    topics: SelectedTopics,
    /// channel id -> message type, for the selected channels only
    routes: HashMap<u16, (MessageType, String)>,
    /// chunk data offset (what the indexed reader asks for) -> chunk record offset
    chunk_starts: HashMap<u64, u64>,
}

fn mcap_err(path: &Path, detail: impl Into<String>) -> InputError {
    InputError::Mcap { path: path.to_path_buf(), detail: detail.into() }
}

fn describe_mcap_error(e: &mcap::McapError) -> String {
    match e {
        mcap::McapError::UnexpectedEof => "truncated MCAP file (ends in the middle of a record)".into(),
        mcap::McapError::UnexpectedEoc => "corrupt chunk (ends in the middle of a record)".into(),
        other => format!("corrupt MCAP file: {other}"),
    }
}

/// Map `path` and read its summary, with clear errors for non-MCAP and truncated files.
fn map_and_summarize(path: &Path) -> InputResult<(Mapped, mcap::Summary)> {
    super::require_regular_file(path).map_err(|e| InputError::io(path, e))?;
    let file = File::open(path).map_err(|e| InputError::io(path, e))?;
    let mmap = Mapped::file(&file).map_err(|e| InputError::io(path, e))?;
    summarize(path, mmap)
}

/// Anonymous read-only memory holding `bytes` (a recording received or built in memory).
fn map_bytes(path: &Path, bytes: &[u8]) -> InputResult<Mapped> {
    // an empty recording must stay empty (the map itself cannot be)
    if bytes.is_empty() {
        return Err(mcap_err(path, "not an MCAP file (no MCAP magic at the start; 0 bytes)"));
    }
    Mapped::copy_of(bytes).map_err(|e| InputError::io(path, e))
}

/// Check the framing of a mapped file and read its summary (or collect its channels). The
/// summary is parsed into owned values, so the pages read for it are released at the end.
fn summarize(path: &Path, mmap: Mapped) -> InputResult<(Mapped, mcap::Summary)> {
    let bytes: &[u8] = &mmap;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(mcap_err(path, format!("not an MCAP file (no MCAP magic at the start; {} bytes)", bytes.len())));
    }
    if !bytes.ends_with(mcap::MAGIC) || bytes.len() < 2 * mcap::MAGIC.len() + 21 {
        return Err(mcap_err(
            path,
            format!(
                "truncated MCAP file ({} bytes, no footer and end magic): the recording was not finished; \
                 `mcap recover` can rebuild it",
                bytes.len()
            ),
        ));
    }
    let summary = mcap::Summary::read(bytes).map_err(|e| mcap_err(path, format!("reading the summary: {}", describe_mcap_error(&e))))?;
    let mut summary = summary.unwrap_or_default();
    if summary.channels.is_empty() {
        // no summary section, or one without channel records: collect the channels with one
        // bounded linear pass (chunk by chunk; nothing is kept but the channels)
        let mut reader = LinearReader::new(&mmap);
        while let Some(m) = reader.next_message() {
            m.map_err(|e| mcap_err(path, e))?;
        }
        summary.channels.extend(reader.channels().iter().map(|(id, c)| (*id, c.clone())));
    }
    mmap.release(0, mmap.len());
    Ok((mmap, summary))
}

fn channel_infos(summary: &mcap::Summary) -> Vec<ChannelInfo> {
    let counts = summary.stats.as_ref().map(|s| &s.channel_message_counts);
    let mut out: Vec<ChannelInfo> = summary
        .channels
        .values()
        .map(|c| ChannelInfo {
            id: c.id,
            topic: c.topic.clone(),
            schema: c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
            message_encoding: c.message_encoding.clone(),
            message_count: counts.and_then(|m| m.get(&c.id).copied()),
        })
        .collect();
    out.sort_by(|a, b| a.topic.cmp(&b.topic).then(a.id.cmp(&b.id)));
    out
}

fn list(channels: &[ChannelInfo]) -> String {
    if channels.is_empty() {
        return "the file has no channels".into();
    }
    let items: Vec<String> = channels
        .iter()
        .map(|c| {
            let schema = if c.schema.is_empty() { "no schema" } else { c.schema.as_str() };
            match c.message_count {
                Some(n) => format!("{} [{schema}, {n} messages]", c.topic),
                None => format!("{} [{schema}]", c.topic),
            }
        })
        .collect();
    format!("channels in the file: {}", items.join(", "))
}

/// List the channels of an MCAP file (topic, schema, encoding, count).
pub fn list_channels(path: &Path) -> InputResult<Vec<ChannelInfo>> {
    let (_, summary) = map_and_summarize(path)?;
    Ok(channel_infos(&summary))
}

/// Pick the topic of one kind: the user's (checked) or the only candidate.
fn select(
    path: &Path,
    channels: &[ChannelInfo],
    wanted: Option<&str>,
    kinds: &[MessageType],
    kind_name: &str,
    flag: &str,
    required: bool,
) -> InputResult<Option<(String, MessageType)>> {
    let type_names: Vec<&str> = kinds
        .iter()
        .map(|k| match k {
            MessageType::Image => cdr::IMAGE,
            MessageType::CompressedImage => cdr::COMPRESSED_IMAGE,
            MessageType::Imu => cdr::IMU,
            MessageType::NavSatFix => cdr::NAV_SAT_FIX,
        })
        .collect();
    let types = type_names.join(" or ");
    let topic_err = |detail: String| InputError::Topic { path: path.to_path_buf(), detail };
    let check = |c: &ChannelInfo| -> InputResult<(String, MessageType)> {
        let ty = MessageType::from_schema(&c.schema).filter(|t| kinds.contains(t)).ok_or_else(|| {
            topic_err(format!("{kind_name} topic {} has type {:?}, expected {types}", c.topic, c.schema))
        })?;
        if c.message_encoding != "cdr" {
            return Err(topic_err(format!(
                "{kind_name} topic {} has message encoding {:?}; only ROS 2 \"cdr\" is supported",
                c.topic, c.message_encoding
            )));
        }
        Ok((c.topic.clone(), ty))
    };
    if let Some(topic) = wanted {
        let matching: Vec<&ChannelInfo> = channels.iter().filter(|c| c.topic == topic).collect();
        return match matching.as_slice() {
            [] => Err(topic_err(format!("{kind_name} topic {topic} not found; {}", list(channels)))),
            [c] => check(c).map(Some),
            [c, rest @ ..] => {
                if rest.iter().all(|r| r.schema == c.schema) {
                    check(c).map(Some)
                } else {
                    Err(topic_err(format!("{kind_name} topic {topic} has channels of different types; {}", list(channels))))
                }
            }
        };
    }
    let mut candidates: Vec<&ChannelInfo> = channels
        .iter()
        .filter(|c| MessageType::from_schema(&c.schema).is_some_and(|t| kinds.contains(&t)))
        .collect();
    candidates.dedup_by(|a, b| a.topic == b.topic);
    match candidates.as_slice() {
        [] if required => Err(topic_err(format!(
            "no {kind_name} topic (a channel of type {types}); {}; pass {flag} TOPIC",
            list(channels)
        ))),
        [] => Ok(None),
        [c] => check(c).map(Some),
        many => {
            let names: Vec<&str> = many.iter().map(|c| c.topic.as_str()).collect();
            Err(topic_err(format!(
                "{} {kind_name} topics ({}): choose one with {flag} TOPIC",
                many.len(),
                names.join(", ")
            )))
        }
    }
}

impl McapSource {
    /// Open a recording and choose its topics (see the module docs). Errors name the file
    /// and list its channels.
    pub fn open(path: &Path, topics: &TopicOptions) -> InputResult<Self> {
        let (mmap, summary) = map_and_summarize(path)?;
        Self::from_summary(path, mmap, summary, topics)
    }

    /// A recording held in memory (copied); `name` stands for the file in messages.
    pub fn from_bytes(name: &Path, bytes: &[u8], topics: &TopicOptions) -> InputResult<Self> {
        let (mmap, summary) = summarize(name, map_bytes(name, bytes)?)?;
        Self::from_summary(name, mmap, summary, topics)
    }

    fn from_summary(path: &Path, mmap: Mapped, summary: mcap::Summary, topics: &TopicOptions) -> InputResult<Self> {
        let channels = channel_infos(&summary);
        let image_kinds = [MessageType::Image, MessageType::CompressedImage];
        let (image, image_type) = select(path, &channels, topics.image.as_deref(), &image_kinds, "camera", "--image-topic", true)?
            .ok_or_else(|| mcap_err(path, "no camera topic"))?;
        let (imu, _) = select(path, &channels, topics.imu.as_deref(), &[MessageType::Imu], "IMU", "--imu-topic", true)?
            .ok_or_else(|| mcap_err(path, "no IMU topic"))?;
        let gnss = select(path, &channels, topics.gnss.as_deref(), &[MessageType::NavSatFix], "GNSS", "--gnss-topic", false)?
            .map(|(t, _)| t);
        let mut routes = HashMap::new();
        for c in &channels {
            let ty = if c.topic == image {
                Some(image_type)
            } else if c.topic == imu {
                Some(MessageType::Imu)
            } else if gnss.as_deref() == Some(c.topic.as_str()) {
                Some(MessageType::NavSatFix)
            } else {
                None
            };
            if let Some(ty) = ty {
                routes.insert(c.id, (ty, c.topic.clone()));
            }
        }
        let topics = SelectedTopics { image, image_type, imu, gnss };
        let chunk_starts = summary
            .chunk_indexes
            .iter()
            .filter_map(|c| c.compressed_data_offset().ok().map(|data| (data, c.chunk_start_offset)))
            .collect();
        Ok(McapSource { path: path.to_path_buf(), mmap, summary, channels, topics, routes, chunk_starts })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn channels(&self) -> &[ChannelInfo] {
        &self.channels
    }

    pub fn topics(&self) -> &SelectedTopics {
        &self.topics
    }

    /// Message count of the selected topics, from the summary statistics (None without).
    pub fn message_count(&self, topic: &str) -> Option<u64> {
        let counts: Vec<u64> = self.channels.iter().filter(|c| c.topic == topic).filter_map(|c| c.message_count).collect();
        (!counts.is_empty()).then(|| counts.iter().sum())
    }

    pub fn describe(&self) -> String {
        let t = &self.topics;
        format!(
            "MCAP {} (camera {}, IMU {}, GNSS {})",
            self.path.display(),
            t.image,
            t.imu,
            t.gnss.as_deref().unwrap_or("none")
        )
    }

    /// Stream the selected topics' messages as [`Event`]s in log-time order. The iterator
    /// stops after the first error it yields.
    pub fn events(&self) -> McapEvents<'_> {
        let mut topics = vec![self.topics.image.clone(), self.topics.imu.clone()];
        topics.extend(self.topics.gnss.clone());
        let mode = if self.summary.chunk_indexes.is_empty() {
            Mode::Linear { reader: Box::new(LinearReader::new(&self.mmap)), last_log_time: 0 }
        } else if peak_overlap(&self.summary.chunk_indexes) > OVERLAP_LIMIT {
            Mode::Failed(Some(mcap_err(
                &self.path,
                format!(
                    "chunk index: chunks overlapping in time hold {} bytes decompressed, over the {} MiB this reader \
                     holds at once; rewrite the file with `mcap sort` or smaller chunks",
                    peak_overlap(&self.summary.chunk_indexes),
                    OVERLAP_LIMIT >> 20
                ),
            )))
        } else {
            let options = IndexedReaderOptions::new().include_topics(topics).with_record_length_limit(RECORD_LIMIT);
            match IndexedReader::new_with_options(&self.summary, options) {
                Ok(reader) => Mode::Indexed { reader: Box::new(reader), released: 0 },
                Err(e) => Mode::Failed(Some(mcap_err(&self.path, format!("chunk index: {}", describe_mcap_error(&e))))),
            }
        };
        McapEvents { src: self, mode, done: false }
    }

    /// Checks the chunk whose data the indexed reader asks for (its record length, declared
    /// and actual decompressed size, CRC) before the crate decodes it; this costs one extra
    /// decompression per chunk. Returns the chunk record's file offset.
    fn check_chunk(&self, data_offset: u64) -> Result<usize, String> {
        let start = self
            .chunk_starts
            .get(&data_offset)
            .and_then(|&s| usize::try_from(s).ok())
            .ok_or_else(|| format!("corrupt chunk index: no chunk record for the chunk data at offset {data_offset}"))?;
        let records = &self.mmap[..self.mmap.len() - mcap::MAGIC.len()];
        match record_at(records, start, "file")? {
            Some((rec, _)) if rec.opcode == mcap::records::op::CHUNK => chunk_records(rec.body, rec.offset).map(|_| start),
            _ => Err(format!("corrupt chunk index: no chunk record at offset {start}")),
        }
    }

    fn decode(&self, channel_id: u16, log_time: u64, data: &[u8]) -> Option<InputResult<Event>> {
        let (ty, topic) = self.routes.get(&channel_id)?;
        let msg_err = |e: CdrError| InputError::Message {
            path: self.path.clone(),
            topic: topic.clone(),
            log_time,
            detail: e.to_string(),
        };
        let stamp = |t: cdr::Time| if t.sec == 0 && t.nanosec == 0 { log_time as i64 } else { t.to_ns() };
        let event = match ty {
            MessageType::Image => cdr::decode_image(data).map_err(msg_err).and_then(|m| {
                let encoding = ImageEncoding::from_raw_encoding(&m.encoding).ok_or_else(|| InputError::Message {
                    path: self.path.clone(),
                    topic: topic.clone(),
                    log_time,
                    detail: format!("unsupported image encoding {:?} (supported: rgb8, bgr8, mono8, 8UC1, rgba8, bgra8)", m.encoding),
                })?;
                Ok(Event::Image {
                    stamp_ns: stamp(m.header.stamp),
                    width: m.width,
                    height: m.height,
                    encoding,
                    step: m.step,
                    data: m.data,
                })
            }),
            MessageType::CompressedImage => cdr::decode_compressed_image(data).map_err(msg_err).and_then(|m| {
                let encoding = ImageEncoding::from_compressed_format(&m.format).ok_or_else(|| InputError::Message {
                    path: self.path.clone(),
                    topic: topic.clone(),
                    log_time,
                    detail: format!("unsupported compressed image format {:?} (supported: png, jpeg)", m.format),
                })?;
                Ok(Event::Image { stamp_ns: stamp(m.header.stamp), width: 0, height: 0, encoding, step: 0, data: m.data })
            }),
            MessageType::Imu => cdr::decode_imu(data).map_err(msg_err).map(|m| Event::Imu {
                stamp_ns: stamp(m.header.stamp),
                accel: m.linear_acceleration,
                gyro: m.angular_velocity,
            }),
            MessageType::NavSatFix => cdr::decode_nav_sat_fix(data).map_err(msg_err).map(|m| Event::Gnss {
                stamp_ns: stamp(m.header.stamp),
                lat: m.latitude,
                lon: m.longitude,
                alt: m.altitude,
                status: m.status,
                covariance: GnssCovariance::from_nav_sat_fix(m.position_covariance, m.position_covariance_type),
            }),
        };
        Some(event)
    }
}

enum Mode<'a> {
    /// `released`: the file's pages before this offset have been released (see `next`).
    Indexed { reader: Box<IndexedReader>, released: usize },
    Linear { reader: Box<LinearReader<'a>>, last_log_time: u64 },
    Failed(Option<InputError>),
}

/// Iterator over an [`McapSource`]'s events.
pub struct McapEvents<'a> {
    src: &'a McapSource,
    mode: Mode<'a>,
    done: bool,
}

impl McapEvents<'_> {
    fn fail(&mut self, e: InputError) -> Option<InputResult<Event>> {
        self.done = true;
        Some(Err(e))
    }
}

impl Iterator for McapEvents<'_> {
    type Item = InputResult<Event>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let src = self.src;
        let bytes: &[u8] = &src.mmap;
        loop {
            match &mut self.mode {
                Mode::Failed(e) => {
                    self.done = true;
                    return e.take().map(Err);
                }
                Mode::Indexed { reader, released } => {
                    let event = match reader.next_event() {
                        None => {
                            self.done = true;
                            return None;
                        }
                        Some(Err(e)) => Err(describe_mcap_error(&e)),
                        Some(Ok(IndexedReadEvent::ReadChunkRequest { offset, length })) => {
                            let chunk = usize::try_from(offset)
                                .ok()
                                .and_then(|o| o.checked_add(length).map(|end| (o, end)))
                                .and_then(|(o, end)| bytes.get(o..end).map(|c| (c, end)));
                            match chunk {
                                None => Err(format!(
                                    "corrupt chunk index: chunk data at offset {offset} ({length} bytes) lies outside the \
                                     {}-byte file",
                                    bytes.len()
                                )),
                                Some((chunk, end)) => match src.check_chunk(offset).and_then(|record_start| {
                                    reader
                                        .insert_chunk_record_data(offset, chunk)
                                        .map(|()| record_start)
                                        .map_err(|e| format!("chunk at offset {offset}: {}", describe_mcap_error(&e)))
                                }) {
                                    Ok(record_start) => {
                                        // the reader holds its own decompressed copy now: release
                                        // the chunk's pages and those between it and the last
                                        // released offset (message indexes; a chunk there not yet
                                        // read, when chunks are out of file order, faults back in)
                                        src.mmap.release((*released).min(record_start), end);
                                        *released = (*released).max(end);
                                        continue;
                                    }
                                    Err(e) => Err(e),
                                },
                            }
                        }
                        Some(Ok(IndexedReadEvent::Message { header, data })) => {
                            match src.decode(header.channel_id, header.log_time, data) {
                                Some(Ok(ev)) => return Some(Ok(ev)),
                                Some(Err(e)) => return self.fail(e),
                                None => continue, // a channel that shares a topic filter but is not routed
                            }
                        }
                    };
                    match event {
                        Err(detail) => return self.fail(mcap_err(&src.path, detail)),
                        Ok(()) => continue,
                    }
                }
                Mode::Linear { reader, last_log_time } => match reader.next_message() {
                    None => {
                        self.done = true;
                        return None;
                    }
                    Some(Err(detail)) => return self.fail(mcap_err(&src.path, detail)),
                    Some(Ok(m)) => {
                        if !src.routes.contains_key(&m.channel_id) {
                            continue;
                        }
                        if m.log_time < *last_log_time {
                            let detail = format!(
                                "messages are not in log-time order ({} after {}) and the file has no chunk index to \
                                 sort them; rewrite it with `mcap sort`",
                                m.log_time, last_log_time
                            );
                            return self.fail(mcap_err(&src.path, detail));
                        }
                        *last_log_time = m.log_time;
                        match src.decode(m.channel_id, m.log_time, m.data) {
                            Some(Ok(ev)) => return Some(Ok(ev)),
                            Some(Err(e)) => return self.fail(e),
                            None => continue,
                        }
                    }
                },
            }
        }
    }
}
