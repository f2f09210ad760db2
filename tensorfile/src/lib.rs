//! cedm-tensorfile: the one `.safetensors` reader and writer of the workspace.
//!
//! Policy files, datasets, trajectories, ARS snapshots and golden files are all safetensors:
//! an 8-byte little-endian header length, a JSON header (dtype, shape and byte range of every
//! tensor, and string `__metadata__`), then the little-endian tensor bytes. Parsing and
//! validation of that layout are the `safetensors` crate's; this crate adds what every reader
//! here needs on top: tensors widened to `f32`/`f64` with the dtype checked, the metadata as a
//! sorted map, and a writer that owns its tensors so a file can be read, edited and written back
//! (the bad-file tests do).
//!
//! Byte casts go through `bytemuck` (`pod_collect_to_vec` copies, so the tensor bytes need no
//! alignment) and every word through `from_le`/`to_le`, so the files are the same on any host.
//!
//! `no_std` with `alloc`, so the policy loader in `cedm-models` uses it too.
//!
//! ```
//! use cedm_tensorfile::{Dtype, File, Writer};
//!
//! let mut w = Writer::new();
//! w.meta("format_version", "1").f32("weight", &[2, 2], &[1.0, 2.0, 3.0, 4.0]);
//! let bytes = w.to_bytes().unwrap();
//!
//! let f = File::parse(&bytes).unwrap();
//! assert_eq!(f.meta("format_version"), Some("1"));
//! let t = f.tensor("weight").unwrap();
//! assert_eq!((t.dtype(), t.shape()), (Dtype::F32, &[2, 2][..]));
//! assert_eq!(t.to_f32(), Some(vec![1.0, 2.0, 3.0, 4.0]));
//! ```
#![no_std]

extern crate alloc;

use alloc::collections::BTreeMap;
use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec::Vec;

pub use safetensors::Dtype;
use safetensors::SafeTensors;
use safetensors::tensor::TensorView;

/// Why a file could not be read or written.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// The bytes are not a safetensors file: a bad header, or a truncated file.
    #[error("{message}")]
    Parse { message: String },
    /// A tensor whose bytes do not match its dtype and shape (one to be written, or one in a
    /// file read), or that a truncated file ends inside.
    #[error("tensor '{name}': {message}")]
    Tensor { name: String, message: String },
}

fn parse_err(e: safetensors::SafeTensorError) -> Error {
    Error::Parse {
        message: format!("{e}"),
    }
}

/// The `__metadata__` of a file, without the cost of keeping its tensors.
pub fn read_metadata(bytes: &[u8]) -> Result<BTreeMap<String, String>, Error> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(parse_err)?;
    Ok(meta
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default())
}

/// The JSON header of a file: bytes `8..8 + n`, `n` the little-endian `u64` the file starts with.
/// A prefix of the file that holds the header is enough; `None` when `bytes` is shorter.
pub fn header(bytes: &[u8]) -> Option<&[u8]> {
    let n = usize::try_from(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?)).ok()?;
    bytes.get(8..8usize.checked_add(n)?)
}

/// The `__metadata__` of a file from its header alone: `bytes` may stop where the header ends
/// (safetensors' own [`read_metadata`] wants the whole file, data included). `None` when the
/// header is missing or is not a JSON object.
pub fn header_metadata(bytes: &[u8]) -> Option<BTreeMap<String, String>> {
    let h: BTreeMap<String, serde_json::Value> = serde_json::from_slice(header(bytes)?).ok()?;
    let Some(serde_json::Value::Object(m)) = h.get("__metadata__") else {
        return Some(BTreeMap::new());
    };
    Some(
        m.iter()
            .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string())))
            .collect(),
    )
}

/// A parsed file: its metadata and its tensors, borrowed from the bytes.
#[derive(Debug)]
pub struct File<'a> {
    st: SafeTensors<'a>,
    metadata: BTreeMap<String, String>,
}

impl<'a> File<'a> {
    /// Parse and validate the header (offsets, sizes, dtypes) of `bytes`.
    /// A file whose header is sound but whose data does not fit it is refused naming the tensor
    /// at fault ([`Error::Tensor`]): one whose byte range is not what its dtype and shape need,
    /// or the one the file ends inside.
    pub fn parse(bytes: &'a [u8]) -> Result<File<'a>, Error> {
        let checked = read_metadata(bytes).and_then(|metadata| {
            let st = SafeTensors::deserialize(bytes).map_err(parse_err)?;
            Ok(File { st, metadata })
        });
        checked.map_err(|e| tensor_at_fault(bytes).unwrap_or(e))
    }

    /// Every `__metadata__` entry (empty when the file has none).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// One `__metadata__` entry.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// The tensor called `name`, if the file has one.
    pub fn tensor(&self, name: &str) -> Option<Tensor<'a>> {
        self.st.tensor(name).ok().map(|view| Tensor { view })
    }

    pub fn has(&self, name: &str) -> bool {
        self.st.tensor(name).is_ok()
    }

    /// Every tensor, sorted by name.
    pub fn tensors(&self) -> Vec<(String, Tensor<'a>)> {
        let mut v: Vec<(String, Tensor<'a>)> = self
            .st
            .tensors()
            .into_iter()
            .map(|(n, view)| (n, Tensor { view }))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }
}

/// The tensor a refused file's fault lies in, read from its header: the first, in data order,
/// whose byte range does not hold its dtype and shape, or that runs past the end of the file.
/// `None` when the header itself is unreadable (safetensors' message says why).
fn tensor_at_fault(bytes: &[u8]) -> Option<Error> {
    let header = header(bytes)?;
    let have = bytes.len() - 8 - header.len();
    let header: BTreeMap<String, serde_json::Value> = serde_json::from_slice(header).ok()?;
    let mut tensors = Vec::new();
    for (name, t) in header.iter().filter(|(k, _)| *k != "__metadata__") {
        let dtype: Dtype = serde_json::from_value(t.get("dtype")?.clone()).ok()?;
        let shape: Vec<usize> = serde_json::from_value(t.get("shape")?.clone()).ok()?;
        let (start, end): (usize, usize) =
            serde_json::from_value(t.get("data_offsets")?.clone()).ok()?;
        tensors.push((start, end, name, dtype, shape));
    }
    tensors.sort_by_key(|t| (t.0, t.1));
    tensors
        .into_iter()
        .find_map(|(start, end, name, dtype, shape)| {
            let need = shape
                .iter()
                .try_fold(dtype.bitsize(), |b, &d| b.checked_mul(d))?
                / 8;
            let message = if end.checked_sub(start) != Some(need) {
                let held = end.saturating_sub(start);
                format!(
                    "{dtype:?} {shape:?} needs {need} bytes, but its data_offsets \
                 [{start}, {end}] hold {held}; the file was written or edited wrongly"
                )
            } else if end > have {
                let into = have.saturating_sub(start);
                format!("the file ends {into} bytes into its {need} bytes of data: it is truncated")
            } else {
                return None;
            };
            Some(Error::Tensor {
                name: name.clone(),
                message,
            })
        })
}

/// One stored tensor: dtype, shape and its bytes in the file.
#[derive(Debug, Clone)]
pub struct Tensor<'a> {
    view: TensorView<'a>,
}

impl<'a> Tensor<'a> {
    pub fn dtype(&self) -> Dtype {
        self.view.dtype()
    }

    pub fn shape(&self) -> &[usize] {
        self.view.shape()
    }

    /// The raw little-endian bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.view.data()
    }

    /// The values as `f32` when the dtype converts exactly: F32, F16 or BF16; `None` otherwise.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        let b = self.bytes();
        Some(match self.dtype() {
            Dtype::F32 => words::<u32>(b).map(f32::from_bits).collect(),
            Dtype::F16 => words::<u16>(b)
                .map(|w| half::f16::from_bits(w).to_f32())
                .collect(),
            Dtype::BF16 => words::<u16>(b)
                .map(|w| half::bf16::from_bits(w).to_f32())
                .collect(),
            _ => return None,
        })
    }

    /// The values as `f64` when the dtype converts exactly: F64, F32, F16, BF16, U8 or BOOL;
    /// `None` otherwise.
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        Some(match self.dtype() {
            Dtype::F64 => words::<u64>(self.bytes()).map(f64::from_bits).collect(),
            Dtype::U8 | Dtype::BOOL => self.bytes().iter().map(|&v| f64::from(v)).collect(),
            _ => self.to_f32()?.into_iter().map(f64::from).collect(),
        })
    }
}

/// Little-endian words of `T` from bytes of any alignment.
fn words<T: LeWord>(b: &[u8]) -> impl Iterator<Item = T> {
    bytemuck::pod_collect_to_vec::<u8, T>(b)
        .into_iter()
        .map(T::le_to_native)
}

/// The unsigned words the dtypes are stored in, and their byte order.
trait LeWord: bytemuck::Pod {
    fn le_to_native(self) -> Self;
    fn native_to_le(self) -> Self;
}

macro_rules! le_word {
    ($($t:ty),*) => {$(
        impl LeWord for $t {
            fn le_to_native(self) -> Self {
                <$t>::from_le(self)
            }
            fn native_to_le(self) -> Self {
                self.to_le()
            }
        }
    )*};
}
le_word!(u16, u32, u64);

fn le_bytes<T: LeWord>(words: impl Iterator<Item = T>) -> Vec<u8> {
    let w: Vec<T> = words.map(T::native_to_le).collect();
    bytemuck::cast_slice::<T, u8>(&w).to_vec()
}

/// The little-endian bytes of `f32` values, as safetensors stores F32.
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    le_bytes(v.iter().map(|x| x.to_bits()))
}

/// The little-endian bytes of `f64` values, as safetensors stores F64.
pub fn f64_bytes(v: &[f64]) -> Vec<u8> {
    le_bytes(v.iter().map(|x| x.to_bits()))
}

/// A tensor to be written: owned, so it can be edited before [`Writer::to_bytes`].
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

/// Builds a file: tensors (a name given twice replaces the first) and `__metadata__`.
///
/// The bytes are reproducible: safetensors orders the tensors by dtype alignment, then name; a
/// file with more than one metadata entry may order those differently run to run.
#[derive(Debug, Clone, Default)]
pub struct Writer {
    pub tensors: Vec<Entry>,
    pub metadata: BTreeMap<String, String>,
}

impl Writer {
    pub fn new() -> Writer {
        Writer::default()
    }

    /// An owned copy of a parsed file, to edit and write back.
    pub fn from_file(f: &File<'_>) -> Writer {
        Writer {
            tensors: f
                .tensors()
                .into_iter()
                .map(|(name, t)| Entry {
                    name,
                    dtype: t.dtype(),
                    shape: t.shape().to_vec(),
                    data: t.bytes().to_vec(),
                })
                .collect(),
            metadata: f.metadata().clone(),
        }
    }

    pub fn meta(&mut self, key: &str, value: impl ToString) -> &mut Writer {
        self.metadata.insert(key.to_string(), value.to_string());
        self
    }

    /// A tensor from its little-endian bytes.
    pub fn raw(&mut self, name: &str, dtype: Dtype, shape: &[usize], data: Vec<u8>) -> &mut Writer {
        self.remove(name);
        self.tensors.push(Entry {
            name: name.to_string(),
            dtype,
            shape: shape.to_vec(),
            data,
        });
        self
    }

    pub fn f32(&mut self, name: &str, shape: &[usize], v: &[f32]) -> &mut Writer {
        self.raw(name, Dtype::F32, shape, f32_bytes(v))
    }

    pub fn f64(&mut self, name: &str, shape: &[usize], v: &[f64]) -> &mut Writer {
        self.raw(name, Dtype::F64, shape, f64_bytes(v))
    }

    pub fn u8(&mut self, name: &str, shape: &[usize], v: &[u8]) -> &mut Writer {
        self.raw(name, Dtype::U8, shape, v.to_vec())
    }

    pub fn get_mut(&mut self, name: &str) -> Option<&mut Entry> {
        self.tensors.iter_mut().find(|e| e.name == name)
    }

    pub fn remove(&mut self, name: &str) -> Option<Entry> {
        let i = self.tensors.iter().position(|e| e.name == name)?;
        Some(self.tensors.remove(i))
    }

    /// The file's bytes; refused when a tensor's bytes do not match its dtype and shape.
    pub fn to_bytes(&self) -> Result<Vec<u8>, Error> {
        let views = self
            .tensors
            .iter()
            .map(|e| {
                TensorView::new(e.dtype, e.shape.clone(), &e.data)
                    .map(|v| (e.name.clone(), v))
                    .map_err(|err| Error::Tensor {
                        name: e.name.clone(),
                        message: format!("{err}"),
                    })
            })
            .collect::<Result<Vec<_>, Error>>()?;
        let md = (!self.metadata.is_empty()).then(|| {
            self.metadata
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect()
        });
        safetensors::serialize(views, md).map_err(|e| Error::Parse {
            message: format!("{e}"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec;

    /// The header's metadata from the whole file and from a prefix that stops at the header's
    /// end, the same as safetensors' `read_metadata` of the whole file; nothing from less.
    #[test]
    fn header_metadata_needs_only_the_header() {
        let mut w = Writer::new();
        w.f32("x", &[64], &[0.5; 64])
            .meta("dataset", "{\"env\": \"hopper\"}");
        let bytes = w.to_bytes().expect("bytes");
        let end = 8 + header(&bytes).expect("header").len();
        let whole = read_metadata(&bytes).expect("metadata");
        assert_eq!(header_metadata(&bytes).as_ref(), Some(&whole));
        assert_eq!(header_metadata(&bytes[..end]).as_ref(), Some(&whole));
        assert_eq!(whole["dataset"], "{\"env\": \"hopper\"}");
        assert!(read_metadata(&bytes[..end]).is_err());
        assert_eq!(header_metadata(&bytes[..end - 1]), None);
    }

    #[test]
    fn every_float_dtype_round_trips() {
        let h = [half::f16::from_f32(1.5), half::f16::from_f32(-2.0)];
        let b = [half::bf16::from_f32(0.25)];
        let mut w = Writer::new();
        w.f32("a", &[3], &[1.0, -0.5, f32::MAX])
            .f64("b", &[1, 2], &[1e300, -3.25])
            .u8("c", &[2], &[0, 7])
            .raw(
                "h",
                Dtype::F16,
                &[2],
                h.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
            .raw(
                "bf",
                Dtype::BF16,
                &[1],
                b.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
            .raw("i", Dtype::I32, &[1], vec![1, 0, 0, 0]);
        let bytes = w.to_bytes().expect("writes");
        let f = File::parse(&bytes).expect("parses");
        let t = |n: &str| f.tensor(n).expect("present");
        assert_eq!(t("a").to_f32(), Some(vec![1.0, -0.5, f32::MAX]));
        assert_eq!(t("b").to_f64(), Some(vec![1e300, -3.25]));
        assert_eq!(t("b").to_f32(), None, "f64 does not narrow silently");
        assert_eq!(t("c").to_f64(), Some(vec![0.0, 7.0]));
        assert_eq!(t("h").to_f32(), Some(vec![1.5, -2.0]));
        assert_eq!(t("bf").to_f64(), Some(vec![0.25]));
        assert_eq!(t("i").to_f64(), None);
        assert!(f.metadata().is_empty());
        let names: Vec<String> = f.tensors().into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["a", "b", "bf", "c", "h", "i"]);
    }

    #[test]
    fn a_rebuilt_file_equals_the_original() {
        let mut w = Writer::new();
        w.meta("k", "v").f32("x", &[2], &[1.0, 2.0]);
        let bytes = w.to_bytes().expect("writes");
        let again = Writer::from_file(&File::parse(&bytes).expect("parses"))
            .to_bytes()
            .expect("writes");
        assert_eq!(bytes, again);
    }

    #[test]
    fn bad_input_is_refused_with_a_message() {
        let mut w = Writer::new();
        w.raw("x", Dtype::F32, &[3], vec![0; 8]);
        let e = w.to_bytes().expect_err("8 bytes are not 3 floats");
        assert!(e.to_string().starts_with("tensor 'x': "), "{e}");
        let e = File::parse(&[1, 2, 3]).expect_err("too short");
        assert!(!e.to_string().is_empty());
    }

    #[test]
    fn a_file_cut_inside_a_tensor_names_it() {
        let mut w = Writer::new();
        w.f32("a", &[2], &[1.0, 2.0]).f32("b", &[4], &[0.0; 4]);
        let bytes = w.to_bytes().expect("writes");
        for cut in [bytes.len() - 1, bytes.len() - 15] {
            let e = File::parse(&bytes[..cut]).expect_err("cut");
            assert!(
                matches!(&e, Error::Tensor { name, .. } if name == "b"),
                "cut {cut}: {e}"
            );
            assert!(e.to_string().contains("truncated"), "{e}");
        }
        // cut inside "a": the first tensor in data order that runs past the end
        let e = File::parse(&bytes[..bytes.len() - 17]).expect_err("cut");
        assert!(
            matches!(&e, Error::Tensor { name, .. } if name == "a"),
            "{e}"
        );
    }
}
