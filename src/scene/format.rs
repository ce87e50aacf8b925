//! The shard framing (docs/SCENE_FORMAT.md): magic, version, length-prefixed records with a
//! CRC-32 each. Every length read from the file is checked against the format's limits and the
//! bytes left in the file before a buffer of that size is allocated.
use std::fmt;
use std::fs::File;
use std::io::{BufReader, Cursor, ErrorKind, Read};
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"DAPSCENE";
pub const FORMAT_VERSION: u32 = 1;
pub const FILE_HEADER_BYTES: u64 = 16;
pub const RECORD_HEADER_BYTES: u64 = 12;
pub const MAX_HEADER_BYTES: u32 = 4 << 20;
pub const MAX_BLOB_BYTES: u32 = 64 << 20;

/// An error naming the shard and, where it is about one, the record (0-based).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneError {
    pub file: String,
    pub record: Option<usize>,
    pub message: String,
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.record {
            Some(i) => write!(f, "{}: record {i}: {}", self.file, self.message),
            None => write!(f, "{}: {}", self.file, self.message),
        }
    }
}

impl std::error::Error for SceneError {}

/// IEEE CRC-32 (zlib's `crc32`), table-driven.
pub struct Crc32 {
    table: [u32; 256],
}

impl Default for Crc32 {
    fn default() -> Self {
        let mut table = [0u32; 256];
        for (i, t) in table.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
            *t = c;
        }
        Crc32 { table }
    }
}

impl Crc32 {
    /// Continues `crc` (0 to start) over `data`.
    pub fn update(&self, crc: u32, data: &[u8]) -> u32 {
        let mut c = !crc;
        for &b in data {
            c = self.table[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
        }
        !c
    }
}

/// One record's raw parts, checksum verified.
pub struct RawRecord {
    pub index: usize,
    pub header: Vec<u8>,
    pub blob: Vec<u8>,
}

/// Reads the records of one shard in order, holding one at a time.
pub struct RecordReader {
    file: Box<dyn Read + Send>,
    path: String,
    size: u64,
    pos: u64,
    next: usize,
    crc: Crc32,
    failed: bool,
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    let mut w = [0u8; 4];
    w.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(w)
}

/// Fills `buf` unless the file ends first; returns how many bytes were read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

impl RecordReader {
    pub fn open(path: impl AsRef<Path>) -> Result<Self, SceneError> {
        let p = path.as_ref();
        let name = p.display().to_string();
        let err = |m: String| SceneError { file: name.clone(), record: None, message: m };
        let f = File::open(p).map_err(|e| err(format!("cannot open: {e}")))?;
        let size = f.metadata().map_err(|e| err(format!("cannot stat: {e}")))?.len();
        Self::from_reader(name, size, Box::new(BufReader::new(f)))
    }

    /// A shard held in memory; `name` stands for the file in errors.
    pub fn from_bytes(name: &str, bytes: Vec<u8>) -> Result<Self, SceneError> {
        let size = bytes.len() as u64;
        Self::from_reader(name.to_string(), size, Box::new(Cursor::new(bytes)))
    }

    /// `size` is the whole shard's length in bytes, against which record lengths are checked.
    fn from_reader(name: String, size: u64, mut file: Box<dyn Read + Send>) -> Result<Self, SceneError> {
        let err = |m: String| SceneError { file: name.clone(), record: None, message: m };
        let mut head = [0u8; FILE_HEADER_BYTES as usize];
        let n = read_full(&mut file, &mut head).map_err(|e| err(format!("cannot read: {e}")))?;
        if n < head.len() || &head[..8] != MAGIC {
            return Err(err("not a scene shard (no DAPSCENE magic at the start)".into()));
        }
        let (version, flags) = (le_u32(&head, 8), le_u32(&head, 12));
        if version != FORMAT_VERSION || flags != 0 {
            return Err(err(format!(
                "format_version {version} flags {flags}; this reader knows format_version {FORMAT_VERSION} with flags 0"
            )));
        }
        Ok(RecordReader {
            file,
            path: name,
            size,
            pos: FILE_HEADER_BYTES,
            next: 0,
            crc: Crc32::default(),
            failed: false,
        })
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn error(&self, record: usize, message: impl Into<String>) -> SceneError {
        SceneError { file: self.path.clone(), record: Some(record), message: message.into() }
    }

    /// The next record, `None` at a clean end of file. After an error the reader stops.
    pub fn next_record(&mut self) -> Option<Result<RawRecord, SceneError>> {
        if self.failed {
            return None;
        }
        let r = self.read_one();
        if matches!(r, Some(Err(_))) {
            self.failed = true;
        }
        r
    }

    fn read_one(&mut self) -> Option<Result<RawRecord, SceneError>> {
        let i = self.next;
        let mut rh = [0u8; RECORD_HEADER_BYTES as usize];
        let n = match read_full(&mut self.file, &mut rh) {
            Ok(n) => n,
            Err(e) => return Some(Err(self.error(i, format!("cannot read: {e}")))),
        };
        if n == 0 {
            return None;
        }
        if n < rh.len() {
            return Some(Err(self.error(i, format!("truncated record header ({n} of {} bytes)", rh.len()))));
        }
        let (hl, bl, crc) = (le_u32(&rh, 0), le_u32(&rh, 4), le_u32(&rh, 8));
        let left = self.size.saturating_sub(self.pos + RECORD_HEADER_BYTES);
        // Checked before anything of these sizes is allocated.
        if hl > MAX_HEADER_BYTES || bl > MAX_BLOB_BYTES || hl as u64 + bl as u64 > left {
            return Some(Err(self.error(
                i,
                format!(
                    "header {hl} + blob {bl} bytes, but {left} bytes are left in the file (limits {MAX_HEADER_BYTES} and {MAX_BLOB_BYTES}): truncated or corrupt"
                ),
            )));
        }
        let mut header = vec![0u8; hl as usize];
        let mut blob = vec![0u8; bl as usize];
        for buf in [&mut header, &mut blob] {
            match read_full(&mut self.file, buf) {
                Ok(k) if k == buf.len() => {}
                Ok(k) => return Some(Err(self.error(i, format!("truncated: {k} of {} bytes", buf.len())))),
                Err(e) => return Some(Err(self.error(i, format!("cannot read: {e}")))),
            }
        }
        let got = self.crc.update(self.crc.update(0, &header), &blob);
        if got != crc {
            return Some(Err(self.error(i, format!("checksum mismatch (stored {crc:08x}, computed {got:08x})"))));
        }
        self.pos += RECORD_HEADER_BYTES + hl as u64 + bl as u64;
        self.next += 1;
        Some(Ok(RawRecord { index: i, header, blob }))
    }
}

/// Whether `path` starts with the shard magic (false when it cannot be read).
pub fn is_scene_shard(path: impl AsRef<Path>) -> bool {
    let mut head = [0u8; 8];
    File::open(path).and_then(|mut f| read_full(&mut f, &mut head)).map(|n| n == 8 && &head == MAGIC).unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_zlib() {
        // zlib.crc32(b"123456789") == 0xCBF43926; chained updates equal one pass.
        let c = Crc32::default();
        assert_eq!(c.update(0, b"123456789"), 0xCBF4_3926);
        assert_eq!(c.update(c.update(0, b"1234"), b"56789"), 0xCBF4_3926);
    }
}
