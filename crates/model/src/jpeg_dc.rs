//! Reduced-scale JPEG decoding (1/8, 1/4, 1/2) in the DCT domain: what libjpeg's scaled decode
//! (`scale_denom = 8`, OpenCV's `IMREAD_REDUCED_COLOR_8`) computes at 1/8 scale, from fewer
//! coefficients, and an area downscale of the full decode at 1/4 and 1/2 scale.
//!
//! At 1/8 scale an 8×8 block of a full-resolution component becomes one pixel, and the 1×1 inverse
//! DCT of a block is its DC term alone: `DC·Q₀/8 + 128` (libjpeg's `jpeg_idct_1x1`, rounded). The
//! AC coefficients of such blocks must still be entropy-decoded to find where the next block
//! starts, but only their *lengths* matter, so this decoder skips them: one table lookup gives, for
//! the next bits of the stream, how many bits the next AC symbols (Huffman code + magnitude bits)
//! take and how many coefficient positions they cover, several symbols at a time when they are
//! short. A block that covers several output pixels — a subsampled component (the chroma of 4:2:0
//! or 4:2:2) at 1/8 scale, every component at 1/4 and 1/2 scale — becomes the means of its 8×8
//! inverse DCT over its 2×2, 4×4, … (up to 1×1: the full IDCT) cells, computed from the
//! coefficients directly (a linear map; at 1/8 scale libjpeg's reduced `jpeg_idct_2x2` computes
//! the same "averages of four outputs"), so chroma keeps its detail and needs no upsampling.
//!
//! Against libjpeg-turbo (OpenCV 4.x) on the same files: bit-identical for 4:4:4 and grayscale,
//! within 0.02 levels mean (float vs. fixed-point rounding) for 4:2:0. For 4:2:2 libjpeg takes
//! only the chroma DC (it scales a component's IDCT by one factor on both axes) and replicates it;
//! the 2×1 cells here are closer to the full decode.
//!
//! Handled: baseline and extended sequential Huffman frames (SOF0, SOF1), 8-bit samples, 1 or 3
//! components with sampling ratios of 1, 2 or 4 (at 1/2 scale: 1 or 2), interleaved or not,
//! restart intervals. Anything else (progressive, arithmetic coding, 12-bit, CMYK/YCCK, DNL,
//! ratio 3, …) is [`DcError::Unsupported`], and data this decoder finds corrupt or truncated is
//! [`DcError::Corrupt`]; the caller ([`crate::preprocess`]) then decodes with `jpeg-decoder` at the
//! same scale, so such files behave exactly as before.
//!
//! The output has `jpeg-decoder`'s reduced-scale geometry (`⌈W/d⌉×⌈H/d⌉`) and colour transform
//! choice (JFIF/Adobe/component ids), with JFIF YCbCr→RGB in 20-bit fixed point.

use crate::preprocess::RgbImage;

/// Why the fast reduced-scale decoder did not produce an image.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DcError {
    /// A valid JPEG variant outside what this decoder handles (decode it another way).
    #[error("not handled by the fast reduced-scale decoder: {0}")]
    Unsupported(&'static str),
    /// Corrupt or truncated data.
    #[error("corrupt JPEG: {0}")]
    Corrupt(String),
}

fn corrupt<T>(message: impl Into<String>) -> Result<T, DcError> {
    Err(DcError::Corrupt(message.into()))
}

// ------------------------------------------------------------------------------------------------
// Entropy-coded data and the bit reader

/// The entropy-coded data of a scan with the byte stuffing removed (`FF 00` → `FF`) and the
/// restart markers taken out, followed by zero bytes so that 8-byte reads need no end test.
struct Segment {
    data: Vec<u8>,
    /// Start of each restart interval in `data` (the first is 0).
    starts: Vec<usize>,
    /// Length of the data proper (without the zero padding).
    len: usize,
    /// Position in the file of the marker that ends the scan (the file length when none does).
    end: usize,
}

/// Zero bytes after the data.
const PAD: usize = 16;

/// Reads the entropy-coded data of a scan from `pos` up to the first marker other than `RSTn`.
fn unstuff(bytes: &[u8], pos: usize) -> Result<Segment, DcError> {
    let rest = bytes.get(pos..).unwrap_or_default();
    let mut data = Vec::with_capacity(rest.len() + PAD);
    let mut starts = vec![0];
    let mut p = 0;
    let end = loop {
        // Find the next 0xFF, 32 bytes at a time, and copy the run before it at once.
        let run = p;
        while let Some(chunk) = rest.get(p..p + 32) {
            if chunk.iter().fold(false, |any, &b| any | (b == 0xFF)) {
                break;
            }
            p += 32;
        }
        while p < rest.len() && rest[p] != 0xFF {
            p += 1;
        }
        data.extend_from_slice(&rest[run..p]);
        if p >= rest.len() {
            break bytes.len();
        }
        // rest[p] == 0xFF: stuffing, fill bytes, a restart marker or the end of the scan.
        let mut q = p + 1;
        while rest.get(q) == Some(&0xFF) {
            q += 1;
        }
        match rest.get(q) {
            Some(0x00) if q == p + 1 => {
                data.push(0xFF);
                p += 2;
            }
            Some(&m @ 0xD0..=0xD7) => {
                if m != 0xD0 + ((starts.len() - 1) % 8) as u8 {
                    return corrupt("restart marker out of sequence");
                }
                starts.push(data.len());
                p = q + 1;
            }
            Some(_) => break pos + p,
            None => break bytes.len(),
        }
    };
    let len = data.len();
    data.resize(len + PAD, 0);
    Ok(Segment {
        data,
        starts,
        len,
        end,
    })
}

/// MSB-first bit buffer over unstuffed data, refilled without branches: bits of `buf` below
/// `nbits` are zero or the true next bits of the stream, so whole 8-byte words can be OR-ed in.
struct BitReader<'a> {
    data: &'a [u8],
    /// Next byte of `data` not yet counted in `nbits`.
    pos: usize,
    buf: u64,
    nbits: u32,
}

impl<'a> BitReader<'a> {
    fn new(data: &'a [u8], pos: usize) -> Self {
        Self {
            data,
            pos,
            buf: 0,
            nbits: 0,
        }
    }

    /// Makes at least 56 bits available (zeros past the end of the data).
    #[inline(always)]
    fn refill(&mut self) {
        let w = match self.data.get(self.pos..self.pos + 8) {
            Some(c) => u64::from_be_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]),
            None => self.tail(),
        };
        self.buf |= w >> self.nbits;
        self.pos += ((63 - self.nbits) >> 3) as usize;
        self.nbits |= 56;
    }

    #[cold]
    fn tail(&self) -> u64 {
        let mut w = [0u8; 8];
        for (i, b) in w.iter_mut().enumerate() {
            *b = self.data.get(self.pos + i).copied().unwrap_or(0);
        }
        u64::from_be_bytes(w)
    }

    /// The next `n` (1..=32) bits, not consumed.
    #[inline(always)]
    fn peek(&self, n: u32) -> u32 {
        debug_assert!(n <= self.nbits);
        (self.buf >> (64 - n)) as u32
    }

    #[inline(always)]
    fn consume(&mut self, n: u32) {
        debug_assert!(n <= self.nbits);
        self.buf <<= n;
        self.nbits -= n;
    }

    /// Bits consumed since the start of the data.
    fn bit_position(&self) -> usize {
        self.pos * 8 - self.nbits as usize
    }
}

// ------------------------------------------------------------------------------------------------
// Huffman tables

/// Bits looked up at once for DC codes.
const DC_BITS: u32 = 9;
/// Bits looked up at once for one AC symbol.
const AC_BITS: u32 = 12;
/// Bits looked up at once when skipping AC symbols (several symbols per lookup when they fit).
const SKIP_BITS: u32 = 13;

/// Canonical Huffman code (Annex C) with the slow decoder for long codes.
struct Canonical {
    /// `maxcode[l]`: the largest code of length `l`, or -1.
    maxcode: [i32; 17],
    /// `delta[l]`: index in `values` of a code of length `l` minus the code.
    delta: [i32; 17],
    values: Vec<u8>,
    /// (code, length) of each symbol, in `values` order.
    codes: Vec<(u32, u32)>,
}

impl Canonical {
    fn new(counts: &[u8; 16], values: &[u8]) -> Result<Self, DcError> {
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        if total > 256 || total != values.len() {
            return corrupt("bad Huffman table size");
        }
        let mut maxcode = [-1i32; 17];
        let mut delta = [0i32; 17];
        let mut codes = Vec::with_capacity(total);
        let mut code = 0u32;
        let mut k = 0usize;
        for len in 1..=16u32 {
            let n = counts[len as usize - 1] as usize;
            if n > 0 {
                delta[len as usize] = k as i32 - code as i32;
                for _ in 0..n {
                    codes.push((code, len));
                    code += 1;
                    k += 1;
                }
                if code > 1 << len {
                    return corrupt("bad Huffman table (code space overflow)");
                }
                maxcode[len as usize] = code as i32 - 1;
            }
            code <<= 1;
        }
        Ok(Self {
            maxcode,
            delta,
            values: values.to_vec(),
            codes,
        })
    }

    /// Decodes one symbol from the 16 bits `bits` whose code is longer than `from` bits:
    /// `(code length, symbol)`.
    fn decode_long(&self, bits: u32, from: u32) -> Option<(u32, u8)> {
        for len in from + 1..=16 {
            let code = (bits >> (16 - len)) as i32;
            if code <= self.maxcode[len as usize] {
                let index = code + self.delta[len as usize];
                return self
                    .values
                    .get(usize::try_from(index).ok()?)
                    .map(|&v| (len, v));
            }
        }
        None
    }

    /// `(code length, symbol)` for every `bits`-bit prefix whose code fits in it (length 0 else).
    fn lookup(&self, bits: u32) -> Vec<(u32, u8)> {
        let mut table = vec![(0u32, 0u8); 1 << bits];
        for (&(code, len), &sym) in self.codes.iter().zip(&self.values) {
            if len <= bits {
                let shift = bits - len;
                for fill in 0..1u32 << shift {
                    table[((code << shift) | fill) as usize] = (len, sym);
                }
            }
        }
        table
    }
}

/// DC table: lookup entry `len << 8 | category` (0 = code longer than [`DC_BITS`]).
struct DcTable {
    lut: Box<[u16; 1 << DC_BITS]>,
    canon: Canonical,
}

impl DcTable {
    fn new(canon: Canonical) -> Self {
        let mut lut = Box::new([0u16; 1 << DC_BITS]);
        for (slot, (len, sym)) in lut.iter_mut().zip(canon.lookup(DC_BITS)) {
            *slot = ((len as u16) << 8) | sym as u16;
        }
        Self { lut, canon }
    }
}

/// Coefficient positions an AC symbol covers: `run + 1`, 16 for ZRL, and [`EOB_ADVANCE`] for an
/// end of block (any `(r, 0)` other than ZRL, as libjpeg treats them).
const EOB_ADVANCE: u32 = 64;

/// Largest magnitude category of an AC coefficient of 8-bit samples (Table F.2); larger ones are
/// corrupt data. With it an AC symbol takes at most 16 + 10 bits, which the refill schedule of
/// [`skip_ac`] relies on.
const MAX_AC_SIZE: u8 = 10;

/// `(bits of code + magnitude, advance)` of AC symbol `sym` with a code of `code_len` bits.
fn ac_symbol(code_len: u32, sym: u8) -> (u32, u32) {
    let (run, size) = ((sym >> 4) as u32, (sym & 15) as u32);
    match (run, size) {
        (15, 0) => (code_len, 16),
        (_, 0) => (code_len, EOB_ADVANCE),
        _ => (code_len + size, run + 1),
    }
}

/// AC table.
///
/// `skip`, on the next [`SKIP_BITS`] bits, for blocks whose AC values are not needed: the run of
/// whole symbols (code + magnitude bits) that fit in those bits, as bit fields `0..5` the bits they
/// take, `5..12` the coefficient positions they advance (the advance that must still fit in the
/// block for the run to apply; 127 when no whole symbol fits), bit 12 set when the run ends with an
/// end of block (so that the advance applied, bits `5..13`, ends the block).
///
/// `value`, on the next [`AC_BITS`] bits, one symbol as [`pack_symbol`] packs it (0 when the code
/// is longer).
struct AcTable {
    skip: Box<[u16; 1 << SKIP_BITS]>,
    value: Box<[u16; 1 << AC_BITS]>,
    canon: Canonical,
}

impl AcTable {
    fn new(canon: Canonical) -> Self {
        // Symbols of a category over MAX_AC_SIZE stay out of both tables (their slow path
        // reports them).
        let mut value = Box::new([0u16; 1 << AC_BITS]);
        for (slot, (len, sym)) in value.iter_mut().zip(canon.lookup(AC_BITS)) {
            if len > 0 && sym & 15 <= MAX_AC_SIZE {
                *slot = pack_symbol(len, sym);
            }
        }
        let single = canon.lookup(SKIP_BITS);
        let mut skip = Box::new([0u16; 1 << SKIP_BITS]);
        let mask = (1u32 << SKIP_BITS) - 1;
        for (index, slot) in skip.iter_mut().enumerate() {
            let index = index as u32;
            let (mut used, mut adv, mut eob) = (0u32, 0u32, false);
            while used < SKIP_BITS {
                let (len, sym) = single[((index << used) & mask) as usize];
                if len == 0 || len > SKIP_BITS - used || sym & 15 > MAX_AC_SIZE {
                    break;
                }
                let (bits, a) = ac_symbol(len, sym);
                if bits > SKIP_BITS - used {
                    break;
                }
                if a == EOB_ADVANCE {
                    used += bits;
                    eob = true;
                    break;
                }
                if adv + a > 64 {
                    break;
                }
                used += bits;
                adv += a;
            }
            *slot = match (used, eob) {
                (0, _) => 127 << 5,
                (_, true) => (used | (adv + 1) << 5 | 1 << 12) as u16,
                (_, false) => (used | adv << 5) as u16,
            };
        }
        Self { skip, value, canon }
    }

    /// The next symbol, packed by [`pack_symbol`].
    #[inline(always)]
    fn symbol(&self, r: &BitReader<'_>) -> Result<u32, DcError> {
        let e = self.value[r.peek(AC_BITS) as usize] as u32;
        if e != 0 {
            return Ok(e);
        }
        match self.canon.decode_long(r.peek(16), AC_BITS) {
            Some((len, sym)) if sym & 15 <= MAX_AC_SIZE => Ok(pack_symbol(len, sym) as u32),
            Some(_) => corrupt("AC magnitude category over 10"),
            None => corrupt("bad Huffman code (or AC category over 10)"),
        }
    }
}

/// An AC symbol with a code of `code_len` bits as bit fields: `0..5` bits of code + magnitude,
/// `5..9` magnitude bits, `9..13` zero run, bit 13 set for an end of block.
fn pack_symbol(code_len: u32, sym: u8) -> u16 {
    let (bits, adv) = ac_symbol(code_len, sym);
    (bits
        | ((sym & 15) as u32) << 5
        | ((sym >> 4) as u32) << 9
        | ((adv == EOB_ADVANCE) as u32) << 13) as u16
}

/// Coefficient positions a symbol packed by [`pack_symbol`] covers (as [`ac_symbol`]).
#[inline(always)]
fn packed_advance(e: u32) -> u32 {
    ((e >> 9) & 15) + 1 + (e >> 13) * (EOB_ADVANCE - 1)
}

// ------------------------------------------------------------------------------------------------
// Block decoding

/// Decodes the DC difference of one block.
#[inline(always)]
fn decode_dc(r: &mut BitReader<'_>, t: &DcTable) -> Result<i16, DcError> {
    r.refill();
    let e = t.lut[r.peek(DC_BITS) as usize];
    let (len, cat) = if e != 0 {
        ((e >> 8) as u32, (e & 0xFF) as u32)
    } else {
        match t.canon.decode_long(r.peek(16), DC_BITS) {
            Some((len, sym)) => (len, sym as u32),
            None => return corrupt("bad Huffman code"),
        }
    };
    if cat > 11 {
        return corrupt("bad DC magnitude category");
    }
    // Without a branch on the category (0 is common and unpredictable).
    let total = len + cat;
    let mag = r.peek(total) & ((1 << cat) - 1);
    r.consume(total);
    Ok(extend(mag, cat) as i16)
}

/// The signed value of `size` magnitude bits `mag` (F.2.2.1); 0 for size 0.
#[inline(always)]
fn extend(mag: u32, size: u32) -> i32 {
    let negative = mag < (1 << size) >> 1;
    mag as i32 - ((negative as i32) << size) + negative as i32
}

/// Skips the AC coefficients of one block.
#[inline(always)]
fn skip_ac(r: &mut BitReader<'_>, t: &AcTable) -> Result<(), DcError> {
    let mut k = 1u32;
    loop {
        // Three lookups per refill: a run of whole symbols takes at most SKIP_BITS (13) of the 56
        // bits, and a single symbol (which refills first) at most 26, leaving 30 for two more runs.
        r.refill();
        for _ in 0..3 {
            let e = t.skip[r.peek(SKIP_BITS) as usize] as u32;
            let advance = e >> 5;
            if k + (advance & 127) <= 64 {
                r.consume(e & 31);
                k += advance;
            } else {
                // Near the end of the block, or a symbol longer than the lookup: one at a time.
                r.refill();
                let e = t.symbol(r)?;
                r.consume(e & 31);
                k += packed_advance(e);
            }
            if k >= 64 {
                return Ok(());
            }
        }
    }
}

/// Natural (row-major) index of each zigzag position.
const ZIGZAG: [usize; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20,
    13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59,
    52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63,
];

/// Most pixels one block becomes (8×8: a full inverse DCT).
const MAX_CELLS: usize = 64;

/// The reduced inverse DCT of a block that becomes `rx × ry` pixels (2 ≤ `rx·ry` ≤ 64; `rx`, `ry`
/// in 1, 2, 4, 8), each the mean of the 8×8 inverse DCT over its cell, as a linear map of the
/// dequantized coefficients.
struct BoxIdct {
    rx: u32,
    ry: u32,
    /// `weights[k][o]`: contribution of the quantized coefficient at zigzag position `k` to output
    /// `o` (row-major in the block's `rx × ry` cells), dequantization included; zero past 63 (where
    /// a corrupt run may point).
    weights: Box<[[f32; MAX_CELLS]; 80]>,
}

/// `axis[i][u]`: the mean over cell `i` (of `n` cells on an axis) of the 1-D DCT basis function
/// `u`, `(1/g) Σ_{x in cell} c(u)/2 · cos((2x+1)uπ/16)` with `g = 8/n`, `c(0) = 1/√2`.
fn axis_means(n: u32) -> [[f64; 8]; 8] {
    let g = 8 / n;
    let mut axis = [[0f64; 8]; 8];
    for (i, row) in axis.iter_mut().take(n as usize).enumerate() {
        for (u, m) in row.iter_mut().enumerate() {
            let c = if u == 0 {
                std::f64::consts::FRAC_1_SQRT_2
            } else {
                1.0
            };
            let i = i as u32;
            *m = (i * g..(i + 1) * g)
                .map(|x| {
                    c / 2.0 * ((2 * x + 1) as f64 * u as f64 * std::f64::consts::PI / 16.0).cos()
                })
                .sum::<f64>()
                / g as f64;
        }
    }
    axis
}

impl BoxIdct {
    fn new(rx: u32, ry: u32, quant: &[u16; 64]) -> Self {
        debug_assert!(rx * ry >= 2 && rx <= 8 && ry <= 8);
        let (ax, ay) = (axis_means(rx), axis_means(ry));
        let mut weights = Box::new([[0f32; MAX_CELLS]; 80]);
        for (k, w) in weights.iter_mut().take(64).enumerate() {
            let (v, u) = (ZIGZAG[k] / 8, ZIGZAG[k] % 8);
            for i in 0..ry as usize {
                for j in 0..rx as usize {
                    let x = ay[i][v] * ax[j][u] * quant[k] as f64;
                    // The even basis functions average to zero over a half or quarter.
                    if x.abs() > 1e-9 {
                        w[i * rx as usize + j] = x as f32;
                    }
                }
            }
        }
        Self { rx, ry, weights }
    }
}

/// Decodes the AC coefficients of one block into the `N = rx·ry` pixel values (less 128) of its
/// reduced IDCT, given its DC coefficient.
#[inline(always)]
fn decode_box<const N: usize>(
    r: &mut BitReader<'_>,
    t: &AcTable,
    idct: &BoxIdct,
    dc: i16,
    out: &mut [f32; MAX_CELLS],
) -> Result<(), DcError> {
    // A local accumulator (not `out`) so that it stays in registers across the loop.
    let mut acc = [0f32; N];
    let w0 = &idct.weights[0];
    for o in 0..N {
        acc[o] = dc as f32 * w0[o];
    }
    let mut k = 1usize;
    while k < 64 {
        r.refill();
        let e = t.symbol(r)?;
        let (total, size) = (e & 31, (e >> 5) & 15);
        let mag = r.peek(total) & ((1 << size) - 1);
        r.consume(total);
        // No branches on the symbol: an end of block or ZRL has value 0, and positions past 63
        // have zero weights.
        let v = extend(mag, size) as f32;
        let w = &idct.weights[k + ((e >> 9) & 15) as usize];
        for o in 0..N {
            acc[o] += v * w[o];
        }
        k += packed_advance(e) as usize;
    }
    out[..N].copy_from_slice(&acc);
    Ok(())
}

// ------------------------------------------------------------------------------------------------
// Frame and scans

#[derive(Clone, Copy)]
struct Component {
    id: u8,
    h: u32,
    v: u32,
    tq: usize,
    scanned: bool,
}

struct Frame {
    width: u32,
    height: u32,
    comps: Vec<Component>,
    hmax: u32,
    vmax: u32,
    mcux: u32,
    mcuy: u32,
    /// Output pixels per block edge of a full-resolution component: 8 / the scale denominator
    /// (1 at 1/8 scale, 2 at 1/4, 4 at 1/2).
    per_block: u32,
    /// Output pixels of each component, `mcux·hmax·per_block × mcuy·vmax·per_block` (the MCU grid
    /// at the output scale).
    planes: Vec<Vec<u8>>,
}

impl Frame {
    fn stride(&self) -> u32 {
        self.mcux * self.hmax * self.per_block
    }

    fn plane_rows(&self) -> u32 {
        self.mcuy * self.vmax * self.per_block
    }
}

fn be16(b: &[u8], i: usize) -> Result<u16, DcError> {
    match b.get(i..i + 2) {
        Some(s) => Ok(u16::from_be_bytes([s[0], s[1]])),
        None => corrupt("truncated segment"),
    }
}

#[inline(always)]
fn dc_pixel(pred: i16, q0: i32) -> u8 {
    ((pred as i32 * q0 + 1028) >> 3).clamp(0, 255) as u8
}

/// Which colour transform jpeg-decoder would apply to a 3-component frame.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Colour {
    YCbCr,
    Rgb,
}

/// Decodes a JPEG at 1/8 scale (`⌈W/8⌉×⌈H/8⌉` RGB) in the DCT domain.
pub fn decode(bytes: &[u8]) -> Result<RgbImage, DcError> {
    decode_scaled(bytes, 8)
}

/// Decodes a JPEG at 1/`denominator` scale (`⌈W/d⌉×⌈H/d⌉` RGB; `denominator` 2, 4 or 8) in the
/// DCT domain: each output pixel is the mean of the full inverse DCT over its `d×d` cell (an area
/// downscale of the full decode), computed from the coefficients; at 1/8 scale a full-resolution
/// component needs only the DC terms. A component whose block would become more than 8 pixels on
/// an axis (4:1:1 chroma at 1/2 scale) is [`DcError::Unsupported`].
pub fn decode_scaled(bytes: &[u8], denominator: u32) -> Result<RgbImage, DcError> {
    decode_scaled_frame(bytes, denominator, None)
}

/// [`decode_scaled`], refusing ([`DcError::Corrupt`], before anything is allocated for it) a frame
/// header other than `expect` (width, height): the preprocessing checked the size of the frame it
/// found, and the frame decoded must be that one.
pub(crate) fn decode_scaled_frame(
    bytes: &[u8],
    denominator: u32,
    expect: Option<(u32, u32)>,
) -> Result<RgbImage, DcError> {
    if !matches!(denominator, 2 | 4 | 8) {
        return Err(DcError::Unsupported("scale other than 1/2, 1/4 or 1/8"));
    }
    let per_block = 8 / denominator;
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return corrupt("no SOI marker");
    }
    let mut dc_tables: [Option<DcTable>; 4] = [None, None, None, None];
    let mut ac_tables: [Option<AcTable>; 4] = [None, None, None, None];
    let mut quant: [Option<[u16; 64]>; 4] = [None; 4];
    let mut restart_interval = 0u32;
    let mut jfif = false;
    let mut adobe: Option<u8> = None;
    let mut frame: Option<Frame> = None;
    let mut pos = 2usize;
    loop {
        if bytes.get(pos) != Some(&0xFF) {
            let complete = frame
                .as_ref()
                .is_some_and(|f| f.comps.iter().all(|c| c.scanned));
            if pos >= bytes.len() && complete {
                break; // no EOI after a complete image: accepted, as libjpeg does
            }
            return corrupt("expected a marker");
        }
        while bytes.get(pos + 1) == Some(&0xFF) {
            pos += 1;
        }
        let Some(&marker) = bytes.get(pos + 1) else {
            return corrupt("truncated marker");
        };
        pos += 2;
        match marker {
            0xD9 => break,
            0x01 | 0xD0..=0xD7 => continue,
            0xD8 => return corrupt("second SOI"),
            0x00 => return corrupt("invalid marker 00"),
            _ => {}
        }
        let len = be16(bytes, pos)? as usize;
        if len < 2 || pos + len > bytes.len() {
            return corrupt("bad segment length");
        }
        let seg = &bytes[pos + 2..pos + len];
        pos += len;
        match marker {
            0xC0 | 0xC1 => {
                if frame.is_some() {
                    return Err(DcError::Unsupported("several frames"));
                }
                frame = Some(parse_sof(seg, per_block, expect)?);
            }
            0xC2 | 0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                return Err(DcError::Unsupported("not a sequential Huffman frame"));
            }
            0xC4 => parse_dht(seg, &mut dc_tables, &mut ac_tables)?,
            0xCC => return Err(DcError::Unsupported("arithmetic coding")),
            0xDB => parse_dqt(seg, &mut quant)?,
            0xDD => {
                restart_interval = be16(seg, 0)? as u32;
            }
            0xDC => return Err(DcError::Unsupported("DNL marker")),
            0xE0 => jfif |= seg.starts_with(b"JFIF\0"),
            0xEE if seg.len() >= 12 && seg.starts_with(b"Adobe\0") => adobe = Some(seg[11]),
            0xDA => {
                let Some(f) = frame.as_mut() else {
                    return corrupt("scan before the frame header");
                };
                let tables = Tables {
                    dc: &dc_tables,
                    ac: &ac_tables,
                    quant: &quant,
                };
                pos = decode_scan(bytes, pos, seg, f, &tables, restart_interval)?;
            }
            _ => {} // APPn, COM, DHP, EXP, JPGn: nothing for us
        }
    }
    let Some(frame) = frame else {
        return corrupt("no frame header");
    };
    if frame.comps.iter().any(|c| !c.scanned) {
        return corrupt("not all components have data");
    }
    let colour = colour_transform(&frame, jfif, adobe)?;
    Ok(assemble(&frame, colour, denominator))
}

fn parse_sof(seg: &[u8], per_block: u32, expect: Option<(u32, u32)>) -> Result<Frame, DcError> {
    if seg.len() < 6 {
        return corrupt("short frame header");
    }
    if seg[0] != 8 {
        return Err(DcError::Unsupported("sample precision is not 8 bits"));
    }
    let height = be16(seg, 1)? as u32;
    let width = be16(seg, 3)? as u32;
    let n = seg[5] as usize;
    if width == 0 || height == 0 {
        return Err(DcError::Unsupported("zero or DNL-defined size"));
    }
    if width as u64 * height as u64 > crate::preprocess::MAX_PIXELS {
        return corrupt(format!("{width}x{height} is over the pixel limit"));
    }
    if let Some((w, h)) = expect
        && (w, h) != (width, height)
    {
        return corrupt(format!(
            "the frame header says {width}x{height}, the file's header {w}x{h}"
        ));
    }
    if n != 1 && n != 3 {
        return Err(DcError::Unsupported("component count other than 1 or 3"));
    }
    if seg.len() < 6 + 3 * n {
        return corrupt("short frame header");
    }
    let mut comps = Vec::with_capacity(n);
    for i in 0..n {
        let c = &seg[6 + 3 * i..9 + 3 * i];
        let (h, v) = ((c[1] >> 4) as u32, (c[1] & 15) as u32);
        if !(1..=4).contains(&h) || !(1..=4).contains(&v) || c[2] > 3 {
            return corrupt("bad component in the frame header");
        }
        if comps.iter().any(|o: &Component| o.id == c[0]) {
            return corrupt("duplicate component id");
        }
        comps.push(Component {
            id: c[0],
            h,
            v,
            tq: c[2] as usize,
            scanned: false,
        });
    }
    let hmax = comps.iter().map(|c| c.h).max().unwrap_or(1);
    let vmax = comps.iter().map(|c| c.v).max().unwrap_or(1);
    // Each block of a component covers hmax/h × vmax/v output pixels at 1/8 scale: 1, 2 or 4 on
    // each axis; `per_block` times that at larger scales, at most 8 (a full inverse DCT).
    if comps
        .iter()
        .any(|c| !matches!(hmax / c.h, 1 | 2 | 4) || !matches!(vmax / c.v, 1 | 2 | 4))
        || comps.iter().any(|c| hmax % c.h != 0 || vmax % c.v != 0)
    {
        return Err(DcError::Unsupported("sampling ratio other than 1, 2 or 4"));
    }
    if comps
        .iter()
        .any(|c| per_block * hmax / c.h > 8 || per_block * vmax / c.v > 8)
    {
        return Err(DcError::Unsupported(
            "chroma subsampled 4 times at 1/2 scale (more than 8 pixels per block)",
        ));
    }
    if n > 1 && comps.iter().map(|c| c.h * c.v).sum::<u32>() > 10 {
        return corrupt("more than 10 blocks per MCU");
    }
    let mcux = width.div_ceil(8 * hmax);
    let mcuy = height.div_ceil(8 * vmax);
    let size = (mcux * hmax * per_block) as usize * (mcuy * vmax * per_block) as usize;
    Ok(Frame {
        width,
        height,
        planes: vec![vec![0u8; size]; n],
        comps,
        hmax,
        vmax,
        mcux,
        mcuy,
        per_block,
    })
}

fn parse_dht(
    mut seg: &[u8],
    dc: &mut [Option<DcTable>; 4],
    ac: &mut [Option<AcTable>; 4],
) -> Result<(), DcError> {
    while !seg.is_empty() {
        if seg.len() < 17 {
            return corrupt("short DHT segment");
        }
        let (class, id) = (seg[0] >> 4, (seg[0] & 15) as usize);
        if class > 1 || id > 3 {
            return corrupt("bad Huffman table class or id");
        }
        let mut counts = [0u8; 16];
        counts.copy_from_slice(&seg[1..17]);
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let Some(values) = seg.get(17..17 + total) else {
            return corrupt("short DHT segment");
        };
        let canon = Canonical::new(&counts, values)?;
        if class == 0 {
            dc[id] = Some(DcTable::new(canon));
        } else {
            ac[id] = Some(AcTable::new(canon));
        }
        seg = &seg[17 + total..];
    }
    Ok(())
}

/// Quantization tables, in zigzag order (as stored).
fn parse_dqt(mut seg: &[u8], quant: &mut [Option<[u16; 64]>; 4]) -> Result<(), DcError> {
    while !seg.is_empty() {
        let (precision, id) = ((seg[0] >> 4) as usize, (seg[0] & 15) as usize);
        if precision > 1 || id > 3 {
            return corrupt("bad quantization table precision or id");
        }
        let size = 64 << precision;
        if seg.len() < 1 + size {
            return corrupt("short DQT segment");
        }
        let mut table = [0u16; 64];
        for (k, q) in table.iter_mut().enumerate() {
            *q = if precision == 0 {
                seg[1 + k] as u16
            } else {
                u16::from_be_bytes([seg[1 + 2 * k], seg[2 + 2 * k]])
            };
        }
        quant[id] = Some(table);
        seg = &seg[1 + size..];
    }
    Ok(())
}

struct Tables<'t> {
    dc: &'t [Option<DcTable>; 4],
    ac: &'t [Option<AcTable>; 4],
    quant: &'t [Option<[u16; 64]>; 4],
}

/// One block of an MCU: its component, tables, and where its pixels go.
struct McuBlock<'t> {
    comp: usize,
    dc: &'t DcTable,
    ac: &'t AcTable,
    /// First output pixel of the block in the MCU (or the unit, in a non-interleaved scan).
    dx: u32,
    dy: u32,
    /// Output pixels per MCU (unit) of the scan, across and down.
    mcu_w: u32,
    mcu_h: u32,
    q0: i32,
    /// The reduced IDCT of a subsampled component; `None`: one pixel per block, the DC term.
    idct: Option<BoxIdct>,
}

/// Decodes the scan whose header is `header` and whose data start at `pos`; returns the position
/// of the marker after it.
fn decode_scan(
    bytes: &[u8],
    pos: usize,
    header: &[u8],
    f: &mut Frame,
    tables: &Tables<'_>,
    restart_interval: u32,
) -> Result<usize, DcError> {
    let Some(&ns) = header.first() else {
        return corrupt("short scan header");
    };
    let ns = ns as usize;
    if ns == 0 || ns > 4 || header.len() < 1 + 2 * ns + 3 {
        return corrupt("bad scan header");
    }
    let tail = &header[1 + 2 * ns..];
    if tail[0] != 0 || tail[1] != 63 || tail[2] != 0 {
        return corrupt("sequential scan with spectral selection or successive approximation");
    }
    let mut blocks: Vec<McuBlock<'_>> = Vec::new();
    let mut scan_comps = Vec::with_capacity(ns);
    for i in 0..ns {
        let (id, ids) = (header[1 + 2 * i], header[2 + 2 * i]);
        let Some(c) = f.comps.iter().position(|c| c.id == id) else {
            return corrupt("scan component not in the frame");
        };
        if f.comps[c].scanned || scan_comps.contains(&c) {
            return corrupt("component scanned twice");
        }
        let (Some(Some(dc)), Some(Some(ac))) = (
            tables.dc.get((ids >> 4) as usize),
            tables.ac.get((ids & 15) as usize),
        ) else {
            return corrupt("scan uses an undefined Huffman table");
        };
        let comp = f.comps[c];
        let Some(quant) = tables.quant[comp.tq] else {
            return corrupt("component uses an undefined quantization table");
        };
        f.comps[c].scanned = true;
        scan_comps.push(c);
        // Output pixels per block of this component, and blocks per MCU (1×1 when not interleaved).
        let (rx, ry) = (f.per_block * f.hmax / comp.h, f.per_block * f.vmax / comp.v);
        let (h, v) = if ns == 1 { (1, 1) } else { (comp.h, comp.v) };
        for by in 0..v {
            for bx in 0..h {
                blocks.push(McuBlock {
                    comp: c,
                    dc,
                    ac,
                    dx: bx * rx,
                    dy: by * ry,
                    mcu_w: h * rx,
                    mcu_h: v * ry,
                    q0: quant[0] as i32,
                    idct: (rx, ry).ne(&(1, 1)).then(|| BoxIdct::new(rx, ry, &quant)),
                });
            }
        }
    }
    // Interleaved scans cover the frame's MCUs, a single-component scan the component's own blocks.
    let (units_x, units_y) = if ns == 1 {
        let comp = f.comps[scan_comps[0]];
        (
            (f.width * comp.h).div_ceil(f.hmax).div_ceil(8),
            (f.height * comp.v).div_ceil(f.vmax).div_ceil(8),
        )
    } else {
        (f.mcux, f.mcuy)
    };
    let stride = f.stride() as usize;
    let plane_rows = f.plane_rows() as usize;
    let mut planes: Vec<&mut [u8]> = f.planes.iter_mut().map(|p| p.as_mut_slice()).collect();
    let seg = unstuff(bytes, pos)?;
    let mut pred = [0i16; 4];
    let mut interval = 0;
    let interval_end = |i: usize| {
        if restart_interval == 0 {
            seg.len
        } else {
            seg.starts.get(i + 1).copied().unwrap_or(seg.len)
        }
    };
    let mut r = BitReader::new(&seg.data, 0);
    let mut limit = interval_end(0) * 8;
    let mut left = restart_interval;
    let mut cells = [0f32; MAX_CELLS];
    for uy in 0..units_y {
        for ux in 0..units_x {
            if restart_interval > 0 {
                if left == 0 {
                    interval += 1;
                    let Some(&start) = seg.starts.get(interval) else {
                        return corrupt("restart marker missing");
                    };
                    r = BitReader::new(&seg.data, start);
                    limit = interval_end(interval) * 8;
                    pred = [0; 4];
                    left = restart_interval;
                }
                left -= 1;
            }
            for b in &blocks {
                let diff = decode_dc(&mut r, b.dc)?;
                let p = &mut pred[b.comp];
                *p = p.wrapping_add(diff);
                let (x, y) = (
                    (ux * b.mcu_w + b.dx) as usize,
                    (uy * b.mcu_h + b.dy) as usize,
                );
                let plane = &mut *planes[b.comp];
                match &b.idct {
                    None => {
                        skip_ac(&mut r, b.ac)?;
                        if let Some(slot) = plane.get_mut(y * stride + x) {
                            *slot = dc_pixel(*p, b.q0);
                        }
                    }
                    Some(idct) => {
                        match idct.rx * idct.ry {
                            2 => decode_box::<2>(&mut r, b.ac, idct, *p, &mut cells)?,
                            4 => decode_box::<4>(&mut r, b.ac, idct, *p, &mut cells)?,
                            8 => decode_box::<8>(&mut r, b.ac, idct, *p, &mut cells)?,
                            16 => decode_box::<16>(&mut r, b.ac, idct, *p, &mut cells)?,
                            32 => decode_box::<32>(&mut r, b.ac, idct, *p, &mut cells)?,
                            _ => decode_box::<64>(&mut r, b.ac, idct, *p, &mut cells)?,
                        }
                        let (rx, ry) = (idct.rx as usize, idct.ry as usize);
                        if x + rx <= stride && y + ry <= plane_rows {
                            for i in 0..ry {
                                let row = &mut plane[(y + i) * stride + x..][..rx];
                                for (j, px) in row.iter_mut().enumerate() {
                                    *px = (cells[i * rx + j] + 128.5).clamp(0.0, 255.0) as u8;
                                }
                            }
                        }
                    }
                }
            }
            if r.bit_position() > limit {
                return corrupt("entropy-coded data ended early");
            }
        }
    }
    Ok(seg.end)
}

fn colour_transform(f: &Frame, jfif: bool, adobe: Option<u8>) -> Result<Option<Colour>, DcError> {
    if f.comps.len() == 1 {
        return Ok(None);
    }
    // jpeg-decoder's rules (after entropymine.wordpress.com/2018/10/22/how-is-a-jpeg-images-color-type-determined).
    match (f.comps[0].id, f.comps[1].id, f.comps[2].id) {
        (1, 2, 3) => return Ok(Some(Colour::YCbCr)),
        (82, 71, 66) => return Ok(Some(Colour::Rgb)),
        (1, 34, 35) | (114, 103, 98) => {
            return Err(DcError::Unsupported("big-gamut colour transform"));
        }
        _ => {}
    }
    if jfif {
        return Ok(Some(Colour::YCbCr));
    }
    match adobe {
        Some(0) => Ok(Some(Colour::Rgb)),
        Some(1) | None => Ok(Some(Colour::YCbCr)),
        Some(_) => Err(DcError::Unsupported(
            "Adobe transform other than RGB or YCbCr",
        )),
    }
}

const FIXED: i32 = 20;

fn f2f(x: f32) -> i32 {
    (x * (1 << FIXED) as f32 + 0.5) as i32
}

/// Component planes → interleaved RGB, cut to `⌈W/d⌉×⌈H/d⌉`.
fn assemble(f: &Frame, colour: Option<Colour>, denominator: u32) -> RgbImage {
    let out_w = f.width.div_ceil(denominator) as usize;
    let out_h = f.height.div_ceil(denominator) as usize;
    let stride = f.stride() as usize;
    let mut data = vec![0u8; out_w * out_h * 3];
    let (cr_r, cb_g, cr_g, cb_b) = (f2f(1.40200), f2f(0.34414), f2f(0.71414), f2f(1.77200));
    for (row, out) in data.chunks_exact_mut(out_w * 3).enumerate() {
        let line = |c: usize| &f.planes[c][row * stride..row * stride + out_w];
        match colour {
            None => {
                for (px, &y) in out.chunks_exact_mut(3).zip(line(0)) {
                    px.fill(y);
                }
            }
            Some(Colour::Rgb) => {
                let (r, g, b) = (line(0), line(1), line(2));
                for (i, px) in out.chunks_exact_mut(3).enumerate() {
                    px.copy_from_slice(&[r[i], g[i], b[i]]);
                }
            }
            Some(Colour::YCbCr) => {
                let (ys, cbs, crs) = (line(0), line(1), line(2));
                for (i, px) in out.chunks_exact_mut(3).enumerate() {
                    let y = ((ys[i] as i32) << FIXED) + (1 << (FIXED - 1));
                    let cb = cbs[i] as i32 - 128;
                    let cr = crs[i] as i32 - 128;
                    let clamp = |v: i32| (v >> FIXED).clamp(0, 255) as u8;
                    px[0] = clamp(y + cr_r * cr);
                    px[1] = clamp(y - cb_g * cb - cr_g * cr);
                    px[2] = clamp(y + cb_b * cb);
                }
            }
        }
    }
    RgbImage {
        width: out_w as u32,
        height: out_h as u32,
        data,
    }
}
