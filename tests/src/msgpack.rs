//! msgpack, as much as hand-made openpi frames need: openpi_client's
//! msgpack_numpy layout (bin keys for ndarray fields, str dtype). Written
//! by hand so that a test can send what no encoder would (bad UTF-8,
//! impossible shapes, unknown dtypes).

/// A msgpack value, packed in one fixed form each: fixmap and fixarray
/// (under 16 entries), str8 (under 256 bytes), bin32, uint32.
pub enum Mp<'a> {
    Map(Vec<(Mp<'a>, Mp<'a>)>),
    Str(&'a [u8]),
    Bin(&'a [u8]),
    Arr(Vec<Mp<'a>>),
    Uint(u32),
    True,
}

impl Mp<'_> {
    pub fn pack(&self, out: &mut Vec<u8>) {
        match self {
            Mp::Map(kv) => {
                out.push(0x80 | kv.len() as u8);
                for (k, v) in kv {
                    k.pack(out);
                    v.pack(out);
                }
            }
            Mp::Str(s) => {
                out.extend_from_slice(&[0xd9, s.len() as u8]);
                out.extend_from_slice(s);
            }
            Mp::Bin(b) => {
                out.push(0xc6);
                out.extend_from_slice(&(b.len() as u32).to_be_bytes());
                out.extend_from_slice(b);
            }
            Mp::Arr(a) => {
                out.push(0x90 | a.len() as u8);
                a.iter().for_each(|x| x.pack(out));
            }
            Mp::Uint(n) => {
                out.push(0xce);
                out.extend_from_slice(&n.to_be_bytes());
            }
            Mp::True => out.push(0xc3),
        }
    }
}

/// A msgpack_numpy ndarray: `data` as given, whatever `dtype` and `shape`
/// claim.
pub fn ndarray<'a>(data: &'a [u8], dtype: &'a str, shape: &[u32]) -> Mp<'a> {
    Mp::Map(vec![
        (Mp::Bin(b"__ndarray__"), Mp::True),
        (Mp::Bin(b"data"), Mp::Bin(data)),
        (Mp::Bin(b"dtype"), Mp::Str(dtype.as_bytes())),
        (
            Mp::Bin(b"shape"),
            Mp::Arr(shape.iter().map(|&n| Mp::Uint(n)).collect()),
        ),
    ])
}

/// A LIBERO-layout openpi observation with 8x8 images, packed; `image`,
/// `state` and `prompt` replace the good values when given.
pub fn openpi_obs(image: Option<Mp<'_>>, state: Option<&[f64]>, prompt: &[u8]) -> Vec<u8> {
    let px = [128u8; 8 * 8 * 3];
    let state: Vec<u8> = state
        .unwrap_or(&[0.0; 8])
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let n = (state.len() / 8) as u32;
    let msg = Mp::Map(vec![
        (
            Mp::Str(b"observation/image"),
            image.unwrap_or_else(|| ndarray(&px, "|u1", &[8, 8, 3])),
        ),
        (
            Mp::Str(b"observation/wrist_image"),
            ndarray(&px, "|u1", &[8, 8, 3]),
        ),
        (Mp::Str(b"observation/state"), ndarray(&state, "<f8", &[n])),
        (Mp::Str(b"prompt"), Mp::Str(prompt)),
    ]);
    let mut out = Vec::new();
    msg.pack(&mut out);
    out
}
