//! One observation request read and checked against the policy's I/O contract. Reading
//! needs only the contract, not the model, so it runs on the connection's own thread,
//! beside the inference of other connections' requests.

use std::collections::BTreeMap;

use rmpv::Value;
use robofl_data::io::PolicyIo;

use crate::msgpack_numpy::NdArray;

/// Why one request could not be answered (sent back to the client).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct RequestError(pub String);

/// One camera image as received: `height × width × 3` bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewImage {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

/// The images a connection saw on its previous request (the generation path's past frame
/// when the client sends none).
pub type ViewHistory = Vec<Option<ViewImage>>;

/// A request that passed every check: what the model is given.
#[derive(Clone, Debug, PartialEq)]
pub struct ParsedRequest {
    pub prompt: String,
    /// The state as sent (robot units): delta actions are added back to it.
    pub raw_state: Vec<f32>,
    /// The state under the contract's normalization.
    pub state: Vec<f32>,
    /// Per view slot: the current image (`None` for a slot without a key).
    pub views: Vec<Option<ViewImage>>,
    /// Per view slot: the past image (sent, else the connection's previous one, else the
    /// current one).
    pub past_views: Vec<Option<ViewImage>>,
}

/// Reads requests under a policy's contract.
#[derive(Clone, Debug)]
pub struct RequestReader {
    pub io: PolicyIo,
    /// InternVLA-A1 resizes any image; the stand-in takes only `image_size` squares.
    pub any_image_size: bool,
}

/// Key of the optional past image of a view (`history_stride` steps earlier).
pub fn past_key(image_key: &str) -> String {
    format!("{image_key}_past")
}

impl RequestReader {
    /// Check `request` and read it; `history` becomes this request's images.
    pub fn read(&self, request: &Value, history: &mut ViewHistory) -> Result<ParsedRequest, RequestError> {
        let bad = |m: String| RequestError(m);
        let Value::Map(entries) = request else {
            return Err(bad("the observation must be a map of keys to values".into()));
        };
        let fields: BTreeMap<String, &Value> =
            entries.iter().filter_map(|(k, v)| k.as_str().map(|k| (k.to_string(), v))).collect();
        let io = &self.io;
        let get =
            |k: &str| fields.get(k).copied().ok_or_else(|| bad(format!("observation key '{k}' is missing")));
        let array = |k: &str| -> Result<NdArray, RequestError> {
            NdArray::from_value(get(k)?)
                .ok_or_else(|| bad(format!("'{k}' must be a numpy array")))?
                .map_err(|e| bad(format!("'{k}': {e}")))
        };
        let prompt = match get(&io.prompt_key)? {
            Value::String(s) => s.as_str().unwrap_or_default().to_string(),
            _ => return Err(bad(format!("'{}' must be a string", io.prompt_key))),
        };
        let raw_state =
            array(&io.state_key)?.to_f32().map_err(|e| bad(format!("'{}': {e}", io.state_key)))?;
        if raw_state.len() != io.state_dim {
            return Err(bad(format!(
                "'{}' has {} values, the policy expects {}",
                io.state_key,
                raw_state.len(),
                io.state_dim
            )));
        }
        if raw_state.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("'{}' holds a non-finite value", io.state_key)));
        }
        let mut views = Vec::with_capacity(io.image_keys.len());
        let mut past_views = Vec::with_capacity(io.image_keys.len());
        for (slot, key) in io.image_keys.iter().enumerate() {
            let Some(key) = key else {
                views.push(None);
                past_views.push(None);
                continue;
            };
            let now = self.image(&array(key)?, key)?;
            let before = match fields.get(&past_key(key)) {
                Some(_) => self.image(&array(&past_key(key))?, &past_key(key))?,
                None => history.get(slot).cloned().flatten().unwrap_or_else(|| now.clone()),
            };
            if (now.height, now.width) != (before.height, before.width) {
                return Err(bad("a view's past and current images differ in size".into()));
            }
            views.push(Some(now));
            past_views.push(Some(before));
        }
        *history = views.clone();
        let state = io.normalize_state(&raw_state);
        Ok(ParsedRequest { prompt, raw_state, state, views, past_views })
    }

    /// A uint8 image, HWC or CHW (as LeRobot stores video frames): `image_size` square for
    /// the stand-in, any size up to 4096 for InternVLA-A1 (which resizes with pad).
    fn image(&self, a: &NdArray, key: &str) -> Result<ViewImage, RequestError> {
        let s = self.io.image_size;
        if a.dtype != "|u1" {
            return Err(RequestError(format!("'{key}' has dtype {}, images must be uint8", a.dtype)));
        }
        let fits = |h: usize, w: usize| {
            if self.any_image_size {
                (1..=4096).contains(&h) && (1..=4096).contains(&w)
            } else {
                h == s && w == s
            }
        };
        if let [h, w, 3] = a.shape[..] {
            if fits(h, w) {
                return Ok(ViewImage { height: h, width: w, data: a.data.clone() });
            }
        }
        if let [3, h, w] = a.shape[..] {
            if fits(h, w) {
                let mut out = vec![0u8; h * w * 3];
                for c in 0..3 {
                    for p in 0..h * w {
                        out[p * 3 + c] = a.data[c * h * w + p];
                    }
                }
                return Ok(ViewImage { height: h, width: w, data: out });
            }
        }
        let expected = if self.any_image_size {
            "[H, W, 3] or [3, H, W] with 1 ≤ H, W ≤ 4096".to_string()
        } else {
            format!("[{s}, {s}, 3]")
        };
        Err(RequestError(format!(
            "'{key}' has shape {:?}, the policy expects {expected} (resize with openpi_client.image_tools.resize_with_pad)",
            a.shape
        )))
    }
}
