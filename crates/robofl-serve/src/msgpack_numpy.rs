//! NumPy arrays inside msgpack exactly as `openpi_client.msgpack_numpy` writes them: a
//! map with binary keys `__ndarray__: true`, `data` (raw little-endian bytes), `dtype`
//! (numpy's `dtype.str`, e.g. `<f4`, `|u1`) and `shape`; scalars as `__npgeneric__`.

use rmpv::Value;

/// A decoded NumPy array.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

fn key(map: &[(Value, Value)], name: &str) -> Option<Value> {
    map.iter()
        .find(|(k, _)| match k {
            Value::Binary(b) => b == name.as_bytes(),
            Value::String(s) => s.as_str() == Some(name),
            _ => false,
        })
        .map(|(_, v)| v.clone())
}

/// Why a msgpack value is not a usable numpy array.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArrayError {
    #[error("array without binary 'data'")]
    NoData,
    #[error("array without 'dtype'")]
    NoDtype,
    #[error("array without 'shape'")]
    NoShape,
    #[error("array 'shape' is not a list of sizes")]
    BadShape,
    #[error("unsupported dtype '{0}'")]
    UnsupportedDtype(String),
    #[error("array of shape {shape:?} and dtype {dtype} holds {bytes} bytes")]
    SizeMismatch { shape: Vec<usize>, dtype: String, bytes: usize },
    #[error("dtype '{0}' is not numeric here")]
    NotNumeric(String),
}

/// Why bytes are not one msgpack message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UnpackError {
    #[error("not a msgpack message: {0}")]
    NotMsgpack(String),
    #[error("{0} trailing bytes after the msgpack message")]
    Trailing(usize),
}

impl NdArray {
    /// The array a msgpack value encodes, if it is one.
    pub fn from_value(v: &Value) -> Option<Result<NdArray, ArrayError>> {
        let Value::Map(map) = v else { return None };
        key(map, "__ndarray__")?;
        Some((|| {
            let data = match key(map, "data") {
                Some(Value::Binary(b)) => b,
                _ => return Err(ArrayError::NoData),
            };
            let dtype = match key(map, "dtype") {
                Some(Value::String(s)) => s.into_str().unwrap_or_default(),
                _ => return Err(ArrayError::NoDtype),
            };
            let shape = match key(map, "shape") {
                Some(Value::Array(a)) => a
                    .iter()
                    .map(|d| d.as_u64().and_then(|x| usize::try_from(x).ok()))
                    .collect::<Option<Vec<_>>>()
                    .ok_or(ArrayError::BadShape)?,
                _ => return Err(ArrayError::NoShape),
            };
            let width = element_width(&dtype).ok_or_else(|| ArrayError::UnsupportedDtype(dtype.clone()))?;
            // A peer's shape may overflow: checked, never wrapped or panicking.
            let bytes = shape.iter().try_fold(width, |n, &d| n.checked_mul(d));
            if bytes != Some(data.len()) {
                return Err(ArrayError::SizeMismatch { shape, dtype, bytes: data.len() });
            }
            Ok(NdArray { dtype, shape, data })
        })())
    }

    /// Values as f32 (float and integer dtypes, little-endian or byte-sized).
    pub fn to_f32(&self) -> Result<Vec<f32>, ArrayError> {
        let d = &self.data;
        let le = |n: usize| d.chunks_exact(n);
        Ok(match self.dtype.as_str() {
            "<f4" => le(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            "<f8" => le(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32).collect(),
            "|u1" => d.iter().map(|&b| b as f32).collect(),
            "<i4" => le(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect(),
            "<i8" => le(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")) as f32).collect(),
            other => return Err(ArrayError::NotNumeric(other.to_string())),
        })
    }

    /// An f32 array value, as openpi-client decodes it.
    pub fn f32_value(shape: &[usize], values: &[f32]) -> Value {
        Self::value("<f4", shape, values.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    /// A uint8 array value (an image), as openpi-client encodes it.
    pub fn u8_value(shape: &[usize], data: Vec<u8>) -> Value {
        Self::value("|u1", shape, data)
    }

    fn value(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::String(dtype.into())),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&s| Value::from(s as u64)).collect()),
            ),
        ])
    }
}

fn element_width(dtype: &str) -> Option<usize> {
    match dtype {
        "|u1" | "|i1" | "|b1" => Some(1),
        "<f2" | "<i2" | "<u2" => Some(2),
        "<f4" | "<i4" | "<u4" => Some(4),
        "<f8" | "<i8" | "<u8" => Some(8),
        _ => None,
    }
}

pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

pub fn unpack(bytes: &[u8]) -> Result<Value, UnpackError> {
    let mut cursor = bytes;
    let v = rmpv::decode::read_value(&mut cursor).map_err(|e| UnpackError::NotMsgpack(e.to_string()))?;
    if !cursor.is_empty() {
        return Err(UnpackError::Trailing(cursor.len()));
    }
    Ok(v)
}

/// A string-keyed map value.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::String(k.into()), v)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bytes produced by `openpi_client.msgpack_numpy.packb(np.array([[1, 2]], dtype=np.float32))`
    /// with openpi-client 0.1.2 and msgpack 1.2.4.
    const PACKED_BY_OPENPI: &[u8] = &[
        0x84, 0xc4, 0x0b, 0x5f, 0x5f, 0x6e, 0x64, 0x61, 0x72, 0x72, 0x61, 0x79, 0x5f, 0x5f, 0xc3, 0xc4, 0x04,
        0x64, 0x61, 0x74, 0x61, 0xc4, 0x08, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0x40, 0xc4, 0x05, 0x64,
        0x74, 0x79, 0x70, 0x65, 0xa3, 0x3c, 0x66, 0x34, 0xc4, 0x05, 0x73, 0x68, 0x61, 0x70, 0x65, 0x92, 0x01,
        0x02,
    ];

    #[test]
    fn reads_and_writes_openpi_arrays_byte_for_byte() {
        let v = unpack(PACKED_BY_OPENPI).unwrap();
        let a = NdArray::from_value(&v).unwrap().unwrap();
        assert_eq!((a.dtype.as_str(), a.shape.clone()), ("<f4", vec![1, 2]));
        assert_eq!(a.to_f32().unwrap(), vec![1.0, 2.0]);
        assert_eq!(pack(&NdArray::f32_value(&[1, 2], &[1.0, 2.0])), PACKED_BY_OPENPI);
    }

    #[test]
    fn inconsistent_arrays_are_refused() {
        let mut v = unpack(PACKED_BY_OPENPI).unwrap();
        if let Value::Map(m) = &mut v {
            m[3].1 = Value::Array(vec![Value::from(3u64)]);
        }
        let err = NdArray::from_value(&v).unwrap().unwrap_err();
        assert!(err.to_string().contains("shape [3]"), "{err}");
    }
}
