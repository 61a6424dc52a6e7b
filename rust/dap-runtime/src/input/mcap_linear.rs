//! Bounded reading of MCAP records, used for files without a chunk index (read linearly) and
//! to check every chunk (size, decompressed size, CRC) before the `mcap` crate's indexed
//! reader sees it.
//!
//! Why not the crate's `MessageStream`: on hostile unindexed files it trusts record and chunk
//! lengths (lengths near 2^64 wrap, a too-short attachment record slices out of bounds, a
//! chunk buffer is reserved with a length from the file) and decompresses a chunk without a
//! bound. Here every length is checked against the bytes that are actually there before a
//! slice or an allocation, a chunk's decompressed size is capped at [`CHUNK_LIMIT`] and the
//! decoders stop at the size the chunk declares (decompression bombs), the chunk CRC is
//! checked, and only the record kinds the runtime needs (schema, channel, message, chunk) are
//! parsed; the others are skipped by their (checked) length, as the spec asks of readers.
//!
//! Bounded resident memory: the recording is memory-mapped ([`Mapped`]), and the pages of a
//! file mapping stay resident (counted in the process's RSS, and in a memory cgroup) once
//! read. The readers hand the pages behind their read position back to the kernel
//! ([`Mapped::release`]), so a 2 h recording keeps as few pages resident as a 10 min one.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::ops::Deref;
use std::sync::Arc;

use mcap::records::{op, Record};

/// The largest decompressed chunk accepted (the converter writes ~1 MiB chunks; a camera
/// frame is ~1.5 MB raw). Bounds memory per chunk on hostile files.
pub const CHUNK_LIMIT: usize = 128 << 20;

/// Bytes of opcode + record length before every record body.
const RECORD_PREFIX: usize = 9;

/// The linear reader releases the mapped pages behind its read position each time it has
/// moved this far past the last release (one `madvise` call per 4 MiB of file).
pub(crate) const RELEASE_STEP: usize = 4 << 20;

/// A read-only recording in memory: a regular file mapped with `MAP_SHARED` (what
/// `memmap2::Mmap::map` does), or a copy of bytes in anonymous memory.
pub(crate) struct Mapped {
    map: memmap2::Mmap,
    /// A shared file mapping: only these are released (see [`Mapped::release`]).
    file: bool,
}

impl Mapped {
    /// Map a regular file read-only.
    pub fn file(file: &File) -> std::io::Result<Self> {
        // SAFETY: the map is read-only; a file truncated by another process while mapped would
        // fault, as any mmap reader would (recordings are not written while being read).
        let map = unsafe { memmap2::Mmap::map(file) }?;
        Ok(Mapped { map, file: true })
    }

    /// A copy of `bytes` in anonymous read-only memory (at least one byte long: a map cannot
    /// be empty; the caller refuses empty input).
    pub fn copy_of(bytes: &[u8]) -> std::io::Result<Self> {
        let mut m = memmap2::MmapMut::map_anon(bytes.len().max(1))?;
        m[..bytes.len()].copy_from_slice(bytes);
        Ok(Mapped { map: m.make_read_only()?, file: false })
    }

    /// Hand the resident pages of bytes `start..end` back to the kernel (`MADV_DONTNEED`):
    /// they leave this process's RSS at once, stay in the page cache, and a later read of
    /// the range faults the same bytes back in from the file, so this is only ever a cost,
    /// never a change of what is read. Pages are released whole: the first and last may
    /// hold bytes just outside the range, which fault back in when read. A no-op for anonymous copies (there the advice would zero the bytes) and off
    /// Unix; errors are ignored (it is advice).
    pub fn release(&self, start: usize, end: usize) {
        let end = end.min(self.map.len());
        if !self.file || start >= end {
            return;
        }
        #[cfg(unix)]
        {
            // SAFETY: memmap2 marks MADV_DONTNEED unchecked because on private or anonymous
            // mappings it replaces the contents with zero pages under any live borrow. Here it
            // is applied only to a read-only MAP_SHARED mapping of a regular file (`file` is set
            // by `Mapped::file` alone): the advice drops this process's page-table entries and
            // the next access faults the page back in from the file, with the bytes it had, so
            // every `&[u8]` into the map (borrowed ones included) keeps reading the same values.
            // This rests on the file not being modified while mapped, the assumption
            // `Mapped::file` already makes. The range lies inside the map (`end` clamped to its
            // length, `start < end`).
            let _ = unsafe { self.map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, end - start) };
        }
    }
}

impl Deref for Mapped {
    type Target = [u8];

    fn deref(&self) -> &[u8] {
        &self.map
    }
}

/// One record: opcode, body, and the body's offset (in the file or in the chunk).
#[derive(Debug)]
pub(crate) struct RawRecord<'b> {
    pub opcode: u8,
    pub body: &'b [u8],
    pub offset: usize,
}

/// The record at `pos` of `buf` (`where_` names the buffer in errors), or `None` at the end.
/// Its length is checked against the bytes that are there before anything is sliced.
pub(crate) fn record_at<'b>(buf: &'b [u8], pos: usize, where_: &str) -> Result<Option<(RawRecord<'b>, usize)>, String> {
    if pos >= buf.len() {
        return Ok(None);
    }
    let rest = &buf[pos..];
    if rest.len() < RECORD_PREFIX {
        return Err(format!(
            "truncated record at {where_} offset {pos}: {} bytes left, a record needs at least {RECORD_PREFIX}",
            rest.len()
        ));
    }
    let opcode = rest[0];
    let mut len8 = [0u8; 8];
    len8.copy_from_slice(&rest[1..RECORD_PREFIX]);
    let len = u64::from_le_bytes(len8);
    let avail = rest.len() - RECORD_PREFIX;
    if len > avail as u64 {
        return Err(format!(
            "record at {where_} offset {pos} (opcode 0x{opcode:02x}) claims {len} bytes but only {avail} follow: \
             corrupt or truncated file"
        ));
    }
    let len = len as usize; // <= avail
    let body = &rest[RECORD_PREFIX..RECORD_PREFIX + len];
    Ok(Some((RawRecord { opcode, body, offset: pos }, pos + RECORD_PREFIX + len)))
}

/// A chunk's records, decompressed with the bounds of the module docs and CRC-checked.
/// `body` is the chunk record's body, `offset` its record's offset in the file (for messages).
pub(crate) fn chunk_records(body: &[u8], offset: usize) -> Result<Vec<u8>, String> {
    let (header, data) = match mcap::parse_record(op::CHUNK, body) {
        Ok(Record::Chunk { header, data }) => (header, data),
        Ok(_) => return Err(format!("chunk at offset {offset}: not a chunk record")),
        Err(e) => return Err(format!("chunk at offset {offset}: corrupt chunk header: {e}")),
    };
    let declared = header.uncompressed_size;
    if declared > CHUNK_LIMIT as u64 {
        return Err(format!(
            "chunk at offset {offset} declares {declared} bytes of records, over the {} MiB limit per chunk",
            CHUNK_LIMIT >> 20
        ));
    }
    let declared = declared as usize;
    let records: Vec<u8> = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(&data, declared).map_err(|e| {
            format!("chunk at offset {offset}: zstd data does not decompress to the declared {declared} bytes: {e}")
        })?,
        "lz4" => {
            let decoder = lz4::Decoder::new(&data[..])
                .map_err(|e| format!("chunk at offset {offset}: corrupt lz4 data: {e}"))?;
            let mut out = Vec::new();
            // one byte past the declared size tells a bomb from an exact fit
            decoder
                .take(declared as u64 + 1)
                .read_to_end(&mut out)
                .map_err(|e| format!("chunk at offset {offset}: corrupt lz4 data: {e}"))?;
            out
        }
        other => {
            return Err(format!("chunk at offset {offset}: unsupported compression {other:?} (supported: zstd, lz4, none)"))
        }
    };
    if records.len() > declared {
        return Err(format!("chunk at offset {offset} decompresses to more than the {declared} bytes it declares"));
    }
    if records.len() < declared {
        return Err(format!("chunk at offset {offset} declares {declared} bytes of records but holds {}", records.len()));
    }
    if header.uncompressed_crc != 0 {
        let computed = crc32fast::hash(&records);
        if computed != header.uncompressed_crc {
            return Err(format!(
                "chunk at offset {offset} fails its CRC check (stored 0x{:08x}, computed 0x{computed:08x}): its bytes \
                 were altered; the recording is corrupt",
                header.uncompressed_crc
            ));
        }
    }
    Ok(records)
}

/// A message found by [`LinearReader`].
pub(crate) struct LinearMessage<'b> {
    pub channel_id: u16,
    pub log_time: u64,
    pub data: &'b [u8],
}

/// Walks a whole file's data section (top-level records and the records of each chunk) and
/// yields its messages; schemas and channels are collected on the way.
pub(crate) struct LinearReader<'a> {
    map: &'a Mapped,
    bytes: &'a [u8],
    /// The file's pages before this offset have been released.
    released: usize,
    /// End of the records: the file without its end magic.
    end: usize,
    pos: usize,
    /// The current chunk's records, the read position in it and the chunk's file offset.
    chunk: Option<(Vec<u8>, usize, usize)>,
    schemas: HashMap<u16, Arc<mcap::Schema<'static>>>,
    channels: HashMap<u16, Arc<mcap::Channel<'static>>>,
    done: bool,
}

impl<'a> LinearReader<'a> {
    /// `map` must start and end with the MCAP magic (checked by the caller). The pages
    /// behind the read position are released as it moves on ([`RELEASE_STEP`]).
    pub fn new(map: &'a Mapped) -> Self {
        let bytes: &'a [u8] = map;
        let magic = mcap::MAGIC.len();
        let end = bytes.len().saturating_sub(magic).max(magic.min(bytes.len()));
        LinearReader {
            map,
            bytes,
            released: 0,
            end,
            pos: magic.min(bytes.len()),
            chunk: None,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            done: false,
        }
    }

    /// The channels seen so far.
    pub fn channels(&self) -> &HashMap<u16, Arc<mcap::Channel<'static>>> {
        &self.channels
    }

    /// Handles a schema / channel record; `Ok(Some((channel, log_time, data range)))` for a
    /// message.
    fn record(&mut self, rec: &RawRecord<'_>, where_: &str) -> Result<Option<(u16, u64, usize)>, String> {
        let at = |e: mcap::McapError| format!("{where_} record at offset {} (opcode 0x{:02x}): {e}", rec.offset, rec.opcode);
        match rec.opcode {
            op::SCHEMA => {
                if let Record::Schema { header, data } = mcap::parse_record(op::SCHEMA, rec.body).map_err(at)? {
                    if header.id == 0 {
                        return Err(format!("{where_} offset {}: schema id 0 is reserved", rec.offset));
                    }
                    let schema = mcap::Schema {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                        data: std::borrow::Cow::Owned(data.into_owned()),
                    };
                    self.schemas.insert(schema.id, Arc::new(schema));
                }
                Ok(None)
            }
            op::CHANNEL => {
                if let Record::Channel(c) = mcap::parse_record(op::CHANNEL, rec.body).map_err(at)? {
                    let schema = match c.schema_id {
                        0 => None,
                        id => Some(self.schemas.get(&id).cloned().ok_or_else(|| {
                            format!("{where_} offset {}: channel {} ({}) names schema {id}, which comes nowhere before it", rec.offset, c.id, c.topic)
                        })?),
                    };
                    let channel = mcap::Channel {
                        id: c.id,
                        topic: c.topic,
                        schema,
                        message_encoding: c.message_encoding,
                        metadata: c.metadata,
                    };
                    self.channels.insert(channel.id, Arc::new(channel));
                }
                Ok(None)
            }
            op::MESSAGE => match mcap::parse_record(op::MESSAGE, rec.body).map_err(at)? {
                Record::Message { header, data } => {
                    if !self.channels.contains_key(&header.channel_id) {
                        return Err(format!(
                            "{where_} offset {}: message on channel {}, which no channel record before it defines",
                            rec.offset, header.channel_id
                        ));
                    }
                    // the payload is the tail of the body
                    Ok(Some((header.channel_id, header.log_time, rec.body.len() - data.len())))
                }
                _ => Ok(None),
            },
            _ => Ok(None),
        }
    }

    /// The next message, `None` at the end of the data section (data end or footer record).
    /// After an error the reader yields nothing more.
    pub fn next_message(&mut self) -> Option<Result<LinearMessage<'_>, String>> {
        match self.advance() {
            Ok(Some((in_chunk, start, len, channel_id, log_time))) => {
                let data = if in_chunk {
                    let (buf, _, _) = self.chunk.as_ref()?;
                    &buf[start..start + len]
                } else {
                    &self.bytes[start..start + len]
                };
                Some(Ok(LinearMessage { channel_id, log_time, data }))
            }
            Ok(None) => None,
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }

    /// Finds the next message: (in a chunk, payload start, payload length, channel, log time).
    #[allow(clippy::type_complexity)]
    fn advance(&mut self) -> Result<Option<(bool, usize, usize, u16, u64)>, String> {
        if self.done {
            return Ok(None);
        }
        loop {
            if let Some((buf, pos, chunk_offset)) = self.chunk.take() {
                let where_ = format!("chunk (at file offset {chunk_offset})");
                let Some((rec, next)) = record_at(&buf, pos, &where_)? else {
                    continue; // chunk finished: back to the file's records
                };
                if rec.opcode == op::CHUNK {
                    return Err(format!("{where_}: a chunk inside a chunk at offset {}", rec.offset));
                }
                let found = self.record(&rec, &where_)?;
                let body_start = rec.offset + RECORD_PREFIX;
                let body_len = rec.body.len();
                self.chunk = Some((buf, next, chunk_offset));
                if let Some((channel, log_time, data_off)) = found {
                    return Ok(Some((true, body_start + data_off, body_len - data_off, channel, log_time)));
                }
                continue;
            }
            // everything before `pos` has been read (a message yielded from the file's bytes
            // was borrowed from `self`, so its borrow has ended; a chunk's records are a copy)
            if self.pos - self.released >= RELEASE_STEP {
                self.map.release(self.released, self.pos);
                self.released = self.pos;
            }
            let bytes = self.bytes;
            let Some((rec, next)) = record_at(&bytes[..self.end], self.pos, "file")? else {
                self.done = true;
                self.map.release(self.released, self.pos);
                return Ok(None); // the records end at the end magic without a footer: tolerated
            };
            self.pos = next;
            match rec.opcode {
                op::DATA_END | op::FOOTER => {
                    // the summary section after it only repeats schemas and channels
                    self.done = true;
                    self.map.release(self.released, self.pos);
                    return Ok(None);
                }
                op::CHUNK => {
                    let records = chunk_records(rec.body, rec.offset)?;
                    self.chunk = Some((records, 0, rec.offset));
                }
                _ => {
                    if let Some((channel, log_time, data_off)) = self.record(&rec, "file")? {
                        let start = rec.offset + RECORD_PREFIX + data_off;
                        return Ok(Some((false, start, rec.body.len() - data_off, channel, log_time)));
                    }
                }
            }
        }
    }
}

/// The largest total decompressed size of chunks whose log-time ranges overlap: what the
/// indexed reader holds at once when it merges them into log-time order.
pub(crate) fn peak_overlap(chunks: &[mcap::records::ChunkIndex]) -> u64 {
    // sweep over (time, +size at start / -size after end); starts sort before ends at a tie
    let mut events: Vec<(u64, u8, u64)> = Vec::with_capacity(chunks.len() * 2);
    for c in chunks {
        events.push((c.message_start_time, 0, c.uncompressed_size));
        events.push((c.message_end_time.max(c.message_start_time), 1, c.uncompressed_size));
    }
    events.sort_unstable();
    let (mut now, mut peak) = (0u64, 0u64);
    for (_, kind, size) in events {
        if kind == 0 {
            now = now.saturating_add(size);
            peak = peak.max(now);
        } else {
            now = now.saturating_sub(size);
        }
    }
    peak
}

#[cfg(test)]
mod tests {
    use super::*;

    fn index(start: u64, end: u64, size: u64) -> mcap::records::ChunkIndex {
        mcap::records::ChunkIndex {
            message_start_time: start,
            message_end_time: end,
            chunk_start_offset: 0,
            chunk_length: 0,
            message_index_offsets: Default::default(),
            message_index_length: 0,
            compression: String::new(),
            compressed_size: 0,
            uncompressed_size: size,
        }
    }

    #[test]
    fn peak_overlap_sums_chunks_open_at_once() {
        // disjoint in time: one at a time
        assert_eq!(peak_overlap(&[index(0, 9, 5), index(10, 19, 7), index(20, 29, 3)]), 7);
        // nested and touching ranges count together (a chunk ending at t overlaps one starting at t)
        assert_eq!(peak_overlap(&[index(0, 100, 5), index(10, 20, 7), index(20, 30, 3)]), 15);
        // sizes near u64::MAX saturate instead of wrapping
        assert_eq!(peak_overlap(&[index(0, 1, u64::MAX), index(0, 1, 9)]), u64::MAX);
        assert_eq!(peak_overlap(&[]), 0);
    }

    #[test]
    fn record_at_checks_lengths() {
        let mut buf = vec![0x05];
        buf.extend_from_slice(&3u64.to_le_bytes());
        buf.extend_from_slice(&[1, 2, 3]);
        let (r, next) = record_at(&buf, 0, "t").unwrap().unwrap();
        assert_eq!((r.opcode, r.body, next), (0x05, &[1u8, 2, 3][..], 12));
        assert!(record_at(&buf, 12, "t").unwrap().is_none());
        assert!(record_at(&buf[..11], 0, "t").unwrap_err().contains("claims 3 bytes but only 2 follow"));
        assert!(record_at(&buf[..4], 0, "t").unwrap_err().contains("4 bytes left"));
    }
}
