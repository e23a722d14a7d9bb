//! openpi's wire format: msgpack with numpy arrays as maps (`openpi_client.msgpack_numpy`).
//! An array is `{b"__ndarray__": true, b"data": bytes, b"dtype": "<f4", b"shape": [..]}`, a
//! numpy scalar `{b"__npgeneric__": true, b"data": value, b"dtype": ".."}`; the marker keys are
//! msgpack `bin` (Python bytes), the outer dict keys strings.

use anyhow::{bail, ensure, Context, Result};
use rmpv::Value;

/// One numpy array as it travels: dtype string (`|u1`, `<f4`, ...), shape, raw bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    pub fn from_u8(shape: Vec<usize>, data: Vec<u8>) -> Self {
        Self { dtype: "|u1".into(), shape, data }
    }

    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Self {
        Self { dtype: "<f4".into(), shape, data: values.iter().flat_map(|v| v.to_le_bytes()).collect() }
    }

    /// The element count its shape claims; a product past `usize` is refused, not wrapped.
    fn elements(&self) -> Result<usize> {
        self.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).with_context(|| format!("array shape {:?} claims more elements than memory holds", self.shape))
    }

    /// The values as f32, from any little-endian float or integer dtype.
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        let n = self.elements()?;
        let width = match self.dtype.as_str() {
            "<f4" | "<i4" | "<u4" => 4,
            "<f8" | "<i8" | "<u8" => 8,
            "<f2" | "<i2" | "<u2" => 2,
            "|u1" | "|i1" | "|b1" => 1,
            other => bail!("unsupported dtype {other:?} (expected a little-endian number type such as <f4)"),
        };
        ensure!(n.checked_mul(width) == Some(self.data.len()), "array of shape {:?} and dtype {} has {} bytes, expected {}", self.shape, self.dtype, self.data.len(), n * width);
        let c = self.data.chunks_exact(width);
        Ok(match self.dtype.as_str() {
            "<f4" => c.map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect(),
            "<f8" => c.map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "<f2" => c.map(|b| half_to_f32(u16::from_le_bytes(b.try_into().unwrap()))).collect(),
            "<i4" => c.map(|b| i32::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "<u4" => c.map(|b| u32::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "<i8" => c.map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "<u8" => c.map(|b| u64::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "<i2" => c.map(|b| i16::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "<u2" => c.map(|b| u16::from_le_bytes(b.try_into().unwrap()) as f32).collect(),
            "|i1" => c.map(|b| b[0] as i8 as f32).collect(),
            _ => c.map(|b| b[0] as f32).collect(),
        })
    }

    /// The bytes of a `uint8` array.
    pub fn to_u8(&self) -> Result<&[u8]> {
        ensure!(self.dtype == "|u1", "expected a uint8 array (dtype |u1), got dtype {}", self.dtype);
        ensure!(self.data.len() == self.elements()?, "uint8 array of shape {:?} has {} bytes", self.shape, self.data.len());
        Ok(&self.data)
    }
}

fn half_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f32;
    sign * match exp {
        0 => frac * 2f32.powi(-24),
        31 => if frac == 0.0 { f32::INFINITY } else { f32::NAN },
        e => (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

fn key(k: &str) -> Value {
    Value::Binary(k.as_bytes().to_vec())
}

/// The map msgpack_numpy packs an array as.
pub fn ndarray(a: &NdArray) -> Value {
    Value::Map(vec![
        (key("__ndarray__"), Value::Boolean(true)),
        (key("data"), Value::Binary(a.data.clone())),
        (key("dtype"), Value::String(a.dtype.clone().into())),
        (key("shape"), Value::Array(a.shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

/// A numpy uint64 scalar (how a seed travels from Python).
pub fn npgeneric_u64(v: u64) -> Value {
    Value::Map(vec![(key("__npgeneric__"), Value::Boolean(true)), (key("data"), Value::from(v)), (key("dtype"), Value::String("<u8".into()))])
}

/// A map entry by name (string or bytes key).
pub fn get<'a>(map: &'a Value, name: &str) -> Option<&'a Value> {
    map.as_map()?.iter().find(|(k, _)| k.as_str() == Some(name) || k.as_slice() == Some(name.as_bytes())).map(|(_, v)| v)
}

/// Reads a msgpack_numpy array map.
pub fn as_ndarray(v: &Value) -> Result<NdArray> {
    ensure!(get(v, "__ndarray__").and_then(Value::as_bool) == Some(true), "not a numpy array (no __ndarray__ marker)");
    let data = get(v, "data").and_then(Value::as_slice).context("numpy array without `data` bytes")?.to_vec();
    let dtype = get(v, "dtype").and_then(|d| d.as_str().map(str::to_string).or_else(|| d.as_slice().map(|b| String::from_utf8_lossy(b).into_owned())));
    let dtype = dtype.context("numpy array without a `dtype` string")?;
    let shape = get(v, "shape").and_then(Value::as_array).context("numpy array without a `shape` list")?;
    let shape = shape.iter().map(|d| d.as_u64().map(|d| d as usize).context("shape entries must be non-negative integers")).collect::<Result<Vec<_>>>()?;
    Ok(NdArray { dtype, shape, data })
}

/// An integer, plain or as a numpy scalar.
pub fn as_u64(v: &Value) -> Result<u64> {
    if let Some(n) = v.as_u64() {
        return Ok(n);
    }
    if get(v, "__npgeneric__").and_then(Value::as_bool) == Some(true) {
        return get(v, "data").and_then(Value::as_u64).context("numpy scalar is not a non-negative integer");
    }
    bail!("expected a non-negative integer")
}

pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

pub fn decode(bytes: &[u8]) -> Result<Value> {
    let mut r = bytes;
    let v = rmpv::decode::read_value(&mut r).context("not a msgpack message (truncated or corrupt)")?;
    ensure!(r.is_empty(), "{} bytes after the msgpack message", r.len());
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_and_convert() {
        let a = NdArray::from_f32(vec![2, 3], &[0.5, -1.0, 2.0, 3.0, 4.0, 5.5]);
        let back = as_ndarray(&decode(&encode(&ndarray(&a))).unwrap()).unwrap();
        assert_eq!(back, a);
        assert_eq!(back.to_f32().unwrap(), [0.5, -1.0, 2.0, 3.0, 4.0, 5.5]);
        let f64s = NdArray { dtype: "<f8".into(), shape: vec![2], data: [1.25f64, -2.0].iter().flat_map(|v| v.to_le_bytes()).collect() };
        assert_eq!(f64s.to_f32().unwrap(), [1.25, -2.0]);
        let half = NdArray { dtype: "<f2".into(), shape: vec![2], data: vec![0x00, 0x3c, 0x00, 0xc0] };
        assert_eq!(half.to_f32().unwrap(), [1.0, -2.0]);
        assert_eq!(as_u64(&npgeneric_u64(u64::MAX)).unwrap(), u64::MAX);
        assert_eq!(as_u64(&Value::from(7u64)).unwrap(), 7);
    }

    #[test]
    fn bad_arrays_say_what_is_wrong() {
        let short = NdArray { dtype: "<f4".into(), shape: vec![4], data: vec![0; 12] };
        assert!(short.to_f32().unwrap_err().to_string().contains("has 12 bytes, expected 16"));
        let big_endian = NdArray { dtype: ">f4".into(), shape: vec![1], data: vec![0; 4] };
        assert!(big_endian.to_f32().unwrap_err().to_string().contains("unsupported dtype \">f4\""));
        assert!(NdArray::from_f32(vec![1], &[1.0]).to_u8().unwrap_err().to_string().contains("uint8"));
        assert!(as_ndarray(&Value::from("x")).unwrap_err().to_string().contains("not a numpy array"));
        let bytes = encode(&ndarray(&NdArray::from_u8(vec![3], vec![1, 2, 3])));
        assert!(decode(&bytes[..bytes.len() - 2]).unwrap_err().to_string().contains("truncated"));
    }
}
