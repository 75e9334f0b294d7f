//! Whether an uploaded JPEG holds its whole image. JPEG decoders are lenient by design: at
//! the end of the data, or at any marker inside the entropy-coded data (an appended `FF D9`
//! among them), they go on with zero bits and paint the missing blocks grey rather than
//! fail. So the service walks the entropy-coded data itself, Huffman code by Huffman code
//! (no transform, no pixels), and refuses a file whose scans end before every block of the
//! frame was coded, whose progressive scans leave coefficients unrefined, or that has bytes
//! after its end-of-image marker.
//!
//! Covered: baseline, extended sequential and progressive Huffman JPEGs (what cameras,
//! libjpeg, OpenCV and PIL write). Arithmetic-coded and lossless JPEGs are refused.

/// Why a JPEG is refused; the caller prefixes the field and the format.
pub type Refusal = String;

#[derive(Clone, Copy, Default)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
    /// Blocks across and down in the component's own (non-interleaved) grid.
    blocks_w: usize,
    blocks_h: usize,
}

/// A Huffman table as the JPEG standard decodes it (F.2.2.3): per code length the
/// smallest and largest code and where its symbols start.
#[derive(Clone)]
struct Huffman {
    min_code: [i32; 17],
    max_code: [i32; 17],
    first: [usize; 17],
    symbols: Vec<u8>,
}

impl Huffman {
    fn new(counts: &[u8; 16], symbols: Vec<u8>) -> Result<Self, Refusal> {
        let mut t = Huffman {
            min_code: [0; 17],
            max_code: [-1; 17],
            first: [0; 17],
            symbols,
        };
        let (mut code, mut k) = (0i32, 0usize);
        for len in 1..=16 {
            let n = usize::from(counts[len - 1]);
            t.first[len] = k;
            t.min_code[len] = code;
            code += n as i32;
            k += n;
            if n > 0 {
                t.max_code[len] = code - 1;
            }
            if code > 1 << len {
                return Err("has an invalid Huffman table".into());
            }
            code <<= 1;
        }
        if k != t.symbols.len() {
            return Err("has an invalid Huffman table".into());
        }
        Ok(t)
    }
}

/// The entropy-coded data of one scan, bit by bit: stuffed `FF 00` read as `FF`; any other
/// marker ends the data, and a code that needs bits past it is a cut file.
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    byte: u8,
    left: u32,
}

const CUT: &str = "ends before all of its image was coded (truncated)";
const PADDING: &str =
    "has data after the end of a scan that no block used (truncated and made up to length?)";

impl Bits<'_> {
    fn bit(&mut self) -> Result<u32, Refusal> {
        if self.left == 0 {
            let b = *self.data.get(self.pos).ok_or(CUT)?;
            if b == 0xFF {
                if self.data.get(self.pos + 1) != Some(&0) {
                    return Err(CUT.into());
                }
                self.pos += 2;
            } else {
                self.pos += 1;
            }
            self.byte = b;
            self.left = 8;
        }
        self.left -= 1;
        Ok(u32::from(self.byte >> self.left) & 1)
    }

    fn bits(&mut self, n: u8) -> Result<u32, Refusal> {
        let mut v = 0;
        for _ in 0..n {
            v = (v << 1) | self.bit()?;
        }
        Ok(v)
    }

    fn decode(&mut self, t: &Huffman) -> Result<u8, Refusal> {
        let mut code = 0i32;
        for len in 1..=16 {
            code = (code << 1) | self.bit()? as i32;
            if code <= t.max_code[len] {
                let i = t.first[len] + (code - t.min_code[len]) as usize;
                return t
                    .symbols
                    .get(i)
                    .copied()
                    .ok_or_else(|| "has an invalid Huffman code".into());
            }
        }
        Err("has an invalid Huffman code".into())
    }

    /// At a restart interval's end: the rest of the byte is padding, then an RSTn marker.
    fn restart(&mut self) -> Result<(), Refusal> {
        self.left = 0;
        while self.data.get(self.pos) == Some(&0xFF) && self.data.get(self.pos + 1) == Some(&0xFF) {
            self.pos += 1;
        }
        match (self.data.get(self.pos), self.data.get(self.pos + 1)) {
            (Some(0xFF), Some(0xD0..=0xD7)) => {
                self.pos += 2;
                Ok(())
            }
            _ => Err(CUT.into()),
        }
    }
}

struct Frame {
    progressive: bool,
    width: usize,
    height: usize,
    components: Vec<Component>,
    h_max: usize,
    v_max: usize,
}

/// What the scans so far have coded: per component, sequential scans seen, and for a
/// progressive frame the successive-approximation bit each coefficient has reached (-1:
/// not yet sent) and which coefficients are nonzero (refinement scans depend on it).
struct Coverage {
    sequential_scans: Vec<u32>,
    approximation: Vec<[i8; 64]>,
    nonzero: Vec<Vec<u64>>,
}

fn u16_at(data: &[u8], pos: usize) -> Result<usize, Refusal> {
    match (data.get(pos), data.get(pos + 1)) {
        (Some(a), Some(b)) => Ok(usize::from(*a) << 8 | usize::from(*b)),
        _ => Err(CUT.into()),
    }
}

/// Largest frame walked (samples); the caller has already compared the header's size with
/// the view's, so this only guards direct callers.
const MAX_SAMPLES: usize = 1 << 28;

/// Refuses a JPEG that is not whole: cut anywhere in its headers or scans (whatever bytes
/// were appended), missing scans, or followed by bytes after its end-of-image marker.
pub fn check_jpeg(data: &[u8]) -> Result<(), Refusal> {
    if !data.starts_with(&[0xFF, 0xD8]) {
        return Err("does not start with a JPEG start-of-image marker".into());
    }
    let mut pos = 2;
    let mut frame: Option<Frame> = None;
    let mut coverage: Option<Coverage> = None;
    let mut dc: [Option<Huffman>; 4] = Default::default();
    let mut ac: [Option<Huffman>; 4] = Default::default();
    let mut restart_interval = 0usize;
    loop {
        // Markers, each after optional fill bytes.
        if data.get(pos) != Some(&0xFF) {
            return Err(if pos >= data.len() {
                CUT.into()
            } else {
                "has bytes where a marker belongs".into()
            });
        }
        while data.get(pos) == Some(&0xFF) {
            pos += 1;
        }
        let marker = *data.get(pos).ok_or(CUT)?;
        pos += 1;
        match marker {
            0xD9 => {
                if pos != data.len() {
                    return Err("has bytes after its end-of-image marker".into());
                }
                return match (&frame, &coverage) {
                    (Some(f), Some(c)) => complete(f, c),
                    _ => Err("has no image data".into()),
                };
            }
            0xD0..=0xD7 | 0x01 => continue,
            _ => {}
        }
        let len = u16_at(data, pos)?;
        let body = data
            .get(pos + 2..pos + len)
            .filter(|_| len >= 2)
            .ok_or(CUT)?;
        pos += len;
        match marker {
            0xC0..=0xC2 => {
                if frame.is_some() {
                    return Err("has more than one frame".into());
                }
                let f = parse_frame(body, marker == 0xC2)?;
                let n = f.components.len();
                coverage = Some(Coverage {
                    sequential_scans: vec![0; n],
                    approximation: vec![[-1; 64]; n],
                    nonzero: if f.progressive {
                        f.components
                            .iter()
                            .map(|c| vec![0; c.blocks_w * c.blocks_h])
                            .collect()
                    } else {
                        vec![Vec::new(); n]
                    },
                });
                frame = Some(f);
            }
            0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                return Err(
                    "uses a coding the service does not accept (arithmetic or lossless); \
                     send baseline or progressive JPEG"
                        .into(),
                );
            }
            0xC4 => parse_tables(body, &mut dc, &mut ac)?,
            0xDD => restart_interval = u16_at(body, 0)?,
            0xDA => {
                let (Some(f), Some(c)) = (&frame, &mut coverage) else {
                    return Err("has a scan before its frame header".into());
                };
                let mut bits = Bits {
                    data,
                    pos,
                    byte: 0,
                    left: 0,
                };
                walk_scan(body, f, c, &dc, &ac, restart_interval, &mut bits)?;
                // The scan ends in its last byte, padded with 1-bits (F.1.2.3), and a marker
                // follows at once: anything else is data no block used, as when a cut file
                // was made up to length.
                if bits.left > 0 && bits.byte | (0xFF << bits.left) != 0xFF {
                    return Err(PADDING.into());
                }
                pos = bits.pos;
                if data.get(pos).is_some_and(|b| *b != 0xFF) {
                    return Err(PADDING.into());
                }
            }
            _ => {} // DQT, APPn, COM, DNL: nothing to check here.
        }
    }
}

fn parse_frame(body: &[u8], progressive: bool) -> Result<Frame, Refusal> {
    let bad = || Refusal::from("has an invalid frame header");
    let height = u16_at(body, 1)?;
    let width = u16_at(body, 3)?;
    let n = usize::from(*body.get(5).ok_or_else(bad)?);
    if width == 0 || height == 0 || !(1..=4).contains(&n) || body.len() < 6 + 3 * n {
        return Err(bad());
    }
    if width * height * n > MAX_SAMPLES {
        return Err("is too large".into());
    }
    let mut components: Vec<Component> = (0..n)
        .map(|i| {
            let b = &body[6 + 3 * i..9 + 3 * i];
            Component {
                id: b[0],
                h: usize::from(b[1] >> 4),
                v: usize::from(b[1] & 15),
                ..Default::default()
            }
        })
        .collect();
    if components
        .iter()
        .any(|c| !(1..=4).contains(&c.h) || !(1..=4).contains(&c.v))
    {
        return Err(bad());
    }
    let h_max = components.iter().map(|c| c.h).max().unwrap_or(1);
    let v_max = components.iter().map(|c| c.v).max().unwrap_or(1);
    for c in &mut components {
        c.blocks_w = (width * c.h).div_ceil(h_max).div_ceil(8);
        c.blocks_h = (height * c.v).div_ceil(v_max).div_ceil(8);
    }
    Ok(Frame {
        progressive,
        width,
        height,
        components,
        h_max,
        v_max,
    })
}

fn parse_tables(
    mut body: &[u8],
    dc: &mut [Option<Huffman>; 4],
    ac: &mut [Option<Huffman>; 4],
) -> Result<(), Refusal> {
    while !body.is_empty() {
        let bad = || Refusal::from("has an invalid Huffman table");
        let class_id = body[0];
        let counts: [u8; 16] = body
            .get(1..17)
            .and_then(|c| c.try_into().ok())
            .ok_or_else(bad)?;
        let total: usize = counts.iter().map(|c| usize::from(*c)).sum();
        let symbols = body.get(17..17 + total).ok_or_else(bad)?.to_vec();
        let table = Huffman::new(&counts, symbols)?;
        let id = usize::from(class_id & 15);
        match (class_id >> 4, id) {
            (0, 0..=3) => dc[id] = Some(table),
            (1, 0..=3) => ac[id] = Some(table),
            _ => return Err(bad()),
        }
        body = &body[17 + total..];
    }
    Ok(())
}

/// One scan's component: its index in the frame and its tables.
struct ScanComponent<'t> {
    index: usize,
    dc: Option<&'t Huffman>,
    ac: Option<&'t Huffman>,
}

#[allow(clippy::too_many_arguments)]
fn walk_scan(
    header: &[u8],
    f: &Frame,
    c: &mut Coverage,
    dc: &[Option<Huffman>; 4],
    ac: &[Option<Huffman>; 4],
    restart_interval: usize,
    bits: &mut Bits<'_>,
) -> Result<(), Refusal> {
    let bad = || Refusal::from("has an invalid scan header");
    let n = usize::from(*header.first().ok_or_else(bad)?);
    if !(1..=4).contains(&n) || header.len() != 4 + 2 * n {
        return Err(bad());
    }
    let (ss, se, a) = (header[1 + 2 * n], header[2 + 2 * n], header[3 + 2 * n]);
    let (ah, al) = (a >> 4, a & 15);
    let dc_scan = ss == 0;
    let mut scan = Vec::with_capacity(n);
    for i in 0..n {
        let (id, tables) = (header[1 + 2 * i], header[2 + 2 * i]);
        let index = f
            .components
            .iter()
            .position(|k| k.id == id)
            .ok_or_else(bad)?;
        let (td, ta) = (usize::from(tables >> 4), usize::from(tables & 15));
        let needs_dc = !f.progressive || (dc_scan && ah == 0);
        let needs_ac = !f.progressive || !dc_scan;
        let dct = dc.get(td).and_then(Option::as_ref);
        let act = ac.get(ta).and_then(Option::as_ref);
        if (needs_dc && dct.is_none()) || (needs_ac && act.is_none()) {
            return Err("has a scan whose Huffman table is missing".into());
        }
        scan.push(ScanComponent {
            index,
            dc: dct,
            ac: act,
        });
    }
    if f.progressive {
        if se > 63 || ss > se || (dc_scan && se != 0) || (!dc_scan && n != 1) || al > 13 {
            return Err(bad());
        }
        for s in &scan {
            for k in usize::from(ss)..=usize::from(se) {
                let reached = &mut c.approximation[s.index][k];
                let expected = if ah == 0 { -1 } else { ah as i8 };
                if *reached != expected {
                    return Err("has progressive scans out of order".into());
                }
                *reached = al as i8;
            }
        }
    } else {
        for s in &scan {
            c.sequential_scans[s.index] += 1;
        }
    }

    // The units coded: an interleaved scan codes MCUs of h×v blocks per component, a
    // single-component scan that component's blocks one by one.
    let units = if n == 1 {
        let k = &f.components[scan[0].index];
        k.blocks_w * k.blocks_h
    } else {
        f.width.div_ceil(8 * f.h_max) * f.height.div_ceil(8 * f.v_max)
    };
    let mut eob_run = 0u32;
    for unit in 0..units {
        if restart_interval > 0 && unit > 0 && unit % restart_interval == 0 {
            bits.restart()?;
            eob_run = 0;
        }
        for s in &scan {
            let k = &f.components[s.index];
            let blocks = if n == 1 { 1 } else { k.h * k.v };
            for _ in 0..blocks {
                if !f.progressive {
                    sequential_block(bits, s)?;
                } else if dc_scan {
                    if ah == 0 {
                        dc_diff(bits, s.dc)?;
                    } else {
                        bits.bit()?;
                    }
                } else {
                    let nonzero = c.nonzero[s.index].get_mut(unit).ok_or_else(bad)?;
                    let band = (usize::from(ss), usize::from(se));
                    if ah == 0 {
                        ac_first(bits, s.ac, band, &mut eob_run, nonzero)?;
                    } else {
                        ac_refine(bits, s.ac, band, &mut eob_run, nonzero)?;
                    }
                }
            }
        }
    }
    Ok(())
}

fn table(t: Option<&Huffman>) -> Result<&Huffman, Refusal> {
    t.ok_or_else(|| "has a scan whose Huffman table is missing".into())
}

fn dc_diff(bits: &mut Bits<'_>, t: Option<&Huffman>) -> Result<(), Refusal> {
    let s = bits.decode(table(t)?)?;
    if s > 16 {
        return Err("has an invalid DC code".into());
    }
    bits.bits(s)?;
    Ok(())
}

fn sequential_block(bits: &mut Bits<'_>, s: &ScanComponent<'_>) -> Result<(), Refusal> {
    dc_diff(bits, s.dc)?;
    let ac = table(s.ac)?;
    let mut k = 1;
    while k < 64 {
        let rs = bits.decode(ac)?;
        let (r, size) = (usize::from(rs >> 4), rs & 15);
        if size == 0 {
            if r != 15 {
                break; // end of block
            }
            k += 16;
        } else {
            k += r;
            bits.bits(size)?;
            k += 1;
        }
    }
    if k > 64 {
        return Err("has a block with more than 64 coefficients".into());
    }
    Ok(())
}

fn ac_first(
    bits: &mut Bits<'_>,
    t: Option<&Huffman>,
    (ss, se): (usize, usize),
    eob_run: &mut u32,
    nonzero: &mut u64,
) -> Result<(), Refusal> {
    if *eob_run > 0 {
        *eob_run -= 1;
        return Ok(());
    }
    let t = table(t)?;
    let mut k = ss;
    while k <= se {
        let rs = bits.decode(t)?;
        let (r, size) = (usize::from(rs >> 4), rs & 15);
        if size == 0 {
            if r < 15 {
                *eob_run = (1 << r) + bits.bits(r as u8)? - 1;
                break;
            }
            k += 16;
        } else {
            k += r;
            bits.bits(size)?;
            if k > se {
                return Err("has a block with more than 64 coefficients".into());
            }
            *nonzero |= 1 << k;
            k += 1;
        }
    }
    Ok(())
}

/// libjpeg's `decode_mcu_AC_refine` without the values: one correction bit per
/// coefficient already nonzero, new ones placed past `r` zero coefficients.
fn ac_refine(
    bits: &mut Bits<'_>,
    t: Option<&Huffman>,
    (ss, se): (usize, usize),
    eob_run: &mut u32,
    nonzero: &mut u64,
) -> Result<(), Refusal> {
    let mut k = ss;
    if *eob_run == 0 {
        let t = table(t)?;
        while k <= se {
            let rs = bits.decode(t)?;
            let (mut r, size) = (i32::from(rs >> 4), rs & 15);
            let new = match size {
                0 if r < 15 => {
                    *eob_run = (1 << r) + bits.bits(r as u8)?;
                    break;
                }
                0 => false,
                1 => {
                    bits.bit()?;
                    true
                }
                _ => return Err("has an invalid refinement code".into()),
            };
            while k <= se {
                if *nonzero & (1 << k) != 0 {
                    bits.bit()?;
                } else {
                    if r == 0 {
                        break;
                    }
                    r -= 1;
                }
                k += 1;
            }
            if new {
                if k > se {
                    return Err("has an invalid refinement code".into());
                }
                *nonzero |= 1 << k;
            }
            k += 1;
        }
    }
    if *eob_run > 0 {
        while k <= se {
            if *nonzero & (1 << k) != 0 {
                bits.bit()?;
            }
            k += 1;
        }
        *eob_run -= 1;
    }
    Ok(())
}

/// At the end-of-image marker: every component coded by a sequential scan, or every
/// coefficient of every component refined to its last bit by the progressive ones.
fn complete(f: &Frame, c: &Coverage) -> Result<(), Refusal> {
    let whole = if f.progressive {
        c.approximation.iter().all(|a| a.iter().all(|b| *b == 0))
    } else {
        c.sequential_scans.iter().all(|n| *n == 1)
    };
    if whole {
        Ok(())
    } else {
        Err("is missing scans: part of its image was never coded (truncated)".into())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;

    fn noise(w: u32, h: u32) -> Vec<u8> {
        (0..w * h * 3)
            .map(|i| ((i.wrapping_mul(2_654_435_761) >> 13) as u8) / 2 + (i % 97) as u8)
            .collect()
    }

    fn baseline(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_raw(w, h, noise(w, h)).unwrap();
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
        out.into_inner()
    }

    fn encoded(w: u16, h: u16, progressive: bool, restart: u16, sampling: bool) -> Vec<u8> {
        let mut out = Vec::new();
        let mut e = jpeg_encoder::Encoder::new(&mut out, 85);
        e.set_progressive(progressive);
        e.set_restart_interval(restart);
        if sampling {
            e.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
        }
        e.encode(
            &noise(u32::from(w), u32::from(h)),
            w,
            h,
            jpeg_encoder::ColorType::Rgb,
        )
        .unwrap();
        out
    }

    #[test]
    fn whole_jpegs_of_every_kind_pass_and_every_cut_is_refused() {
        let files = [
            baseline(40, 24),
            encoded(40, 24, false, 0, true),
            encoded(37, 21, false, 2, true),
            encoded(40, 24, true, 0, false),
            encoded(37, 21, true, 0, true),
        ];
        for (i, file) in files.iter().enumerate() {
            check_jpeg(file).unwrap_or_else(|e| panic!("file {i}: {e}"));
            assert!(image::load_from_memory(file).is_ok());
            for cut in 0..file.len() - 2 {
                for tail in [&[][..], &[0xFF, 0xD9], &[0xFF, 0xD0, 0xFF, 0xD9]] {
                    let mut data = file[..cut].to_vec();
                    data.extend_from_slice(tail);
                    assert!(
                        check_jpeg(&data).is_err(),
                        "file {i} cut at {cut} + {tail:?}"
                    );
                }
            }
            let mut padded = file.clone();
            padded.push(0);
            assert!(check_jpeg(&padded).is_err());
        }
    }
}
