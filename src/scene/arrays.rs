//! The arrays of a record's blob: each is named in the header with its dtype, shape, offset and
//! byte count, and is checked against all of them (with overflow-checked products) before it is
//! decoded.
use std::collections::BTreeMap;

use serde::Deserialize;

/// Decoded arrays stay under this many elements each (a 0/255 raster is stored at one bit per
/// value, so its decoded size is not bounded by the blob limit alone).
pub const MAX_ELEMENTS: u64 = 64 << 20;

#[derive(Debug, Clone, Deserialize)]
pub struct ArrayInfo {
    pub dtype: String,
    pub shape: Vec<u64>,
    pub offset: u64,
    pub nbytes: u64,
}

pub type ArrayIndex = BTreeMap<String, ArrayInfo>;

/// A checked view of one array: its shape and its bytes in the blob.
pub struct ArrayView<'a> {
    pub dtype: &'a str,
    pub shape: &'a [u64],
    pub len: usize,
    pub bytes: &'a [u8],
}

pub fn view<'a>(arrays: &'a ArrayIndex, blob: &'a [u8], name: &str) -> Result<ArrayView<'a>, String> {
    let a = arrays.get(name).ok_or_else(|| format!("arrays.{name}: missing"))?;
    let n = a.shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d)).filter(|&n| n <= MAX_ELEMENTS);
    let n = n.ok_or_else(|| format!("arrays.{name}: shape {:?} has more than {MAX_ELEMENTS} elements", a.shape))?;
    let want = match a.dtype.as_str() {
        "bits" => n.div_ceil(8),
        "u8" => n,
        "i32" | "f32" => n * 4,
        other => return Err(format!("arrays.{name}: unknown dtype {other:?} (expected bits, u8, i32 or f32)")),
    };
    let end = a.offset.checked_add(a.nbytes).filter(|&e| e <= blob.len() as u64);
    match end {
        Some(end) if a.nbytes == want => Ok(ArrayView {
            dtype: &a.dtype,
            shape: &a.shape,
            len: n as usize,
            bytes: &blob[a.offset as usize..end as usize],
        }),
        _ => Err(format!(
            "arrays.{name}: {} bytes at offset {} do not hold {}{:?} ({want} bytes) in a {}-byte blob",
            a.nbytes,
            a.offset,
            a.dtype,
            a.shape,
            blob.len()
        )),
    }
}

impl ArrayView<'_> {
    pub fn expect_shape(&self, name: &str, want: &[u64]) -> Result<&Self, String> {
        if self.shape != want {
            return Err(format!("arrays.{name}: shape {:?}, expected {want:?}", self.shape));
        }
        Ok(self)
    }

    /// 0/255 bytes (from `u8` or `bits`).
    pub fn to_u8(&self, name: &str) -> Result<Vec<u8>, String> {
        match self.dtype {
            "u8" => Ok(self.bytes.to_vec()),
            "bits" => {
                Ok((0..self.len).map(|i| if self.bytes[i / 8] & (0x80 >> (i % 8)) != 0 { 255 } else { 0 }).collect())
            }
            d => Err(format!("arrays.{name}: dtype {d}, expected u8 or bits")),
        }
    }

    pub fn to_f32(&self, name: &str) -> Result<Vec<f32>, String> {
        if self.dtype != "f32" {
            return Err(format!("arrays.{name}: dtype {}, expected f32", self.dtype));
        }
        Ok(self.bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn index(dtype: &str, shape: Vec<u64>, offset: u64, nbytes: u64) -> ArrayIndex {
        let mut m = ArrayIndex::new();
        m.insert("a".into(), ArrayInfo { dtype: dtype.into(), shape, offset, nbytes });
        m
    }

    #[test]
    fn bits_decode_msb_first() {
        let blob = [0b1010_0000u8, 0b1000_0000];
        let idx = index("bits", vec![9], 0, 2);
        let v = view(&idx, &blob, "a").expect("view").to_u8("a").expect("u8");
        assert_eq!(v, vec![255, 0, 255, 0, 0, 0, 0, 0, 255]);
    }

    #[test]
    fn sizes_are_checked_before_use() {
        let blob = [0u8; 16];
        for (idx, what) in [
            (index("f32", vec![5], 0, 16), "do not hold"),
            (index("f32", vec![4], 4, 16), "do not hold"),
            (index("u8", vec![u64::MAX, 2], 0, 16), "more than"),
            (index("f32", vec![4], u64::MAX, 16), "do not hold"),
            (index("f64", vec![2], 0, 16), "unknown dtype"),
        ] {
            let e = view(&idx, &blob, "a").err().expect("error");
            assert!(e.contains(what), "{e}");
        }
        assert!(view(&index("f32", vec![2, 2], 0, 16), &blob, "a").is_ok());
    }
}
