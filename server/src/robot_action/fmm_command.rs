//! `lavira-server fmm`: Fast Marching on a grid from a `.npy` file, for side-by-side
//! comparisons with other planners and for debugging maps taken from an episode.
//!
//! Reads a 2-D C-order `.npy` grid (uint8 or bool; also int/float, non-zero =
//! traversable), writes the float32 distance field in cells (+inf = unreachable or
//! blocked) and prints `{"median_ms": …}` for `--repeat` timed solves.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, anyhow, bail};

use super::fmm::{FmmOptions, FmmOrder, FmmSolver};

/// Arguments of the `fmm` diagnostics command.
#[derive(Debug, Clone, clap::Args)]
pub struct FmmArgs {
    /// Input grid (.npy, 2-D, non-zero = traversable).
    #[arg(long)]
    pub grid: PathBuf,
    /// Goal cell as ROW,COL.
    #[arg(long, value_parser = parse_cell)]
    pub goal: (usize, usize),
    /// Output distance field (.npy, float32).
    #[arg(long)]
    pub out: PathBuf,
    /// Scheme order (1 or 2).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub order: u8,
    /// Timed repetitions (median reported).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=10000))]
    pub repeat: u32,
    /// Use the portable scalar lane code even where AVX-512 is available (same field;
    /// for timing the path other processors take).
    #[arg(long)]
    pub scalar: bool,
}

fn parse_cell(s: &str) -> Result<(usize, usize), String> {
    let (r, c) = s
        .split_once(',')
        .ok_or_else(|| format!("expected ROW,COL, got {s:?}"))?;
    let r = r.trim().parse().map_err(|e| format!("row: {e}"))?;
    let c = c.trim().parse().map_err(|e| format!("col: {e}"))?;
    Ok((r, c))
}

/// Runs the command.
pub fn run_fmm_command(args: &FmmArgs) -> anyhow::Result<()> {
    let bytes =
        std::fs::read(&args.grid).with_context(|| format!("reading {}", args.grid.display()))?;
    let grid = Npy::parse(&bytes).with_context(|| format!("parsing {}", args.grid.display()))?;
    let (rows, cols, cells) = grid.traversability()?;
    let options = FmmOptions {
        order: if args.order == 1 {
            FmmOrder::First
        } else {
            FmmOrder::Second
        },
        early_stop: None,
    };
    let mut solver = if args.scalar {
        FmmSolver::scalar_only()
    } else {
        FmmSolver::new()
    };
    let mut times = Vec::with_capacity(args.repeat as usize);
    for _ in 0..args.repeat {
        let t = Instant::now();
        solver.solve(rows, cols, &cells, &[args.goal], &options)?;
        times.push(t.elapsed().as_secs_f64() * 1000.0);
    }
    times.sort_by(f64::total_cmp);
    let median = times.get(times.len() / 2).copied().unwrap_or(0.0);
    write_npy_f32(&args.out, rows, cols, &solver.field())?;
    println!("{}", serde_json::json!({ "median_ms": median }));
    Ok(())
}

/// A parsed `.npy` array (2-D only).
#[derive(Debug)]
pub struct Npy<'a> {
    /// `descr` of the header, e.g. `|u1`, `<f4`.
    pub descr: String,
    /// Shape (rows, cols).
    pub shape: (usize, usize),
    /// Raw data.
    pub data: &'a [u8],
}

impl<'a> Npy<'a> {
    /// Parses the header of a version 1–3 `.npy` file.
    pub fn parse(bytes: &'a [u8]) -> anyhow::Result<Self> {
        if bytes.get(..6) != Some(b"\x93NUMPY") {
            bail!("not a .npy file");
        }
        let major = *bytes.get(6).ok_or_else(|| anyhow!("truncated"))?;
        let (hlen, start) = match major {
            1 => {
                let b = bytes.get(8..10).ok_or_else(|| anyhow!("truncated"))?;
                (u16::from_le_bytes([b[0], b[1]]) as usize, 10)
            }
            2 | 3 => {
                let b = bytes.get(8..12).ok_or_else(|| anyhow!("truncated"))?;
                (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
            }
            v => bail!("unsupported .npy version {v}"),
        };
        let header = bytes
            .get(start..start + hlen)
            .ok_or_else(|| anyhow!("truncated header"))?;
        let header = std::str::from_utf8(header).context("header is not text")?;
        let descr = dict_value(header, "descr")
            .map(|v| v.trim_matches(|c| c == '\'' || c == '"').to_string())
            .ok_or_else(|| anyhow!("header has no descr"))?;
        if dict_value(header, "fortran_order").is_some_and(|v| v.starts_with("True")) {
            bail!("Fortran-order arrays are not supported");
        }
        let shape = header
            .split_once("'shape':")
            .and_then(|(_, rest)| {
                let open = rest.find('(')?;
                let close = rest.find(')')?;
                rest.get(open + 1..close)
            })
            .ok_or_else(|| anyhow!("header has no shape"))?;
        let dims: Vec<usize> = shape
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<usize>())
            .collect::<Result<_, _>>()
            .context("bad shape")?;
        let [rows, cols] = dims[..] else {
            bail!("expected a 2-D array, got shape {dims:?}");
        };
        Ok(Self {
            descr,
            shape: (rows, cols),
            data: bytes.get(start + hlen..).unwrap_or(&[]),
        })
    }

    /// The grid as u8 (1 = traversable).
    pub fn traversability(&self) -> anyhow::Result<(usize, usize, Vec<u8>)> {
        let (rows, cols) = self.shape;
        let n = rows
            .checked_mul(cols)
            .ok_or_else(|| anyhow!("shape too large"))?;
        let width = match self.descr.trim_start_matches(['<', '>', '|', '=']) {
            "u1" | "b1" | "i1" => 1,
            "u2" | "i2" => 2,
            "u4" | "i4" | "f4" => 4,
            "u8" | "i8" | "f8" => 8,
            other => bail!("unsupported dtype {other}"),
        };
        if self.descr.starts_with('>') && width > 1 {
            bail!("big-endian arrays are not supported");
        }
        let data = self
            .data
            .get(..n * width)
            .ok_or_else(|| anyhow!("data shorter than the shape"))?;
        let kind = self.descr.trim_start_matches(['<', '>', '|', '=']);
        let cells = match kind {
            "f4" => data
                .chunks_exact(4)
                .map(|c| u8::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]]) != 0.0))
                .collect(),
            "f8" => data
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    u8::from(f64::from_le_bytes(b) != 0.0)
                })
                .collect(),
            _ => data
                .chunks_exact(width)
                .map(|c| u8::from(c.iter().any(|&b| b != 0)))
                .collect(),
        };
        Ok((rows, cols, cells))
    }

    /// The data as f32 (for `<f4` arrays).
    pub fn to_f32(&self) -> anyhow::Result<Vec<f32>> {
        if self.descr != "<f4" {
            bail!("expected <f4, got {}", self.descr);
        }
        let n = self.shape.0 * self.shape.1;
        let data = self
            .data
            .get(..n * 4)
            .ok_or_else(|| anyhow!("data shorter than the shape"))?;
        Ok(data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

fn dict_value<'h>(header: &'h str, key: &str) -> Option<&'h str> {
    let (_, rest) = header.split_once(&format!("'{key}':"))?;
    let rest = rest.trim_start();
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    rest.get(..end).map(str::trim)
}

/// Writes a 2-D little-endian float32 `.npy` (version 1.0).
pub fn write_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> anyhow::Result<()> {
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    // Pad so that magic + len + header + newline is a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trip_and_command() {
        let dir = std::env::temp_dir().join(format!("lavira-fmm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("f.npy");
        write_npy_f32(&f, 2, 3, &[1.0, 0.0, 2.0, 3.0, f32::INFINITY, 0.5]).unwrap();
        let bytes = std::fs::read(&f).unwrap();
        let npy = Npy::parse(&bytes).unwrap();
        assert_eq!(npy.shape, (2, 3));
        assert_eq!(npy.to_f32().unwrap()[4], f32::INFINITY);
        let (_, _, t) = npy.traversability().unwrap();
        assert_eq!(t, vec![1, 0, 1, 1, 1, 1]);

        let out = dir.join("out.npy");
        let args = FmmArgs {
            grid: f.clone(),
            goal: (0, 0),
            out: out.clone(),
            order: 2,
            repeat: 3,
            scalar: false,
        };
        run_fmm_command(&args).unwrap();
        let field = std::fs::read(&out).unwrap();
        let field = Npy::parse(&field).unwrap().to_f32().unwrap();
        assert_eq!(field[0], 0.0);
        assert!(field[1].is_infinite());
        assert!((field[3] - 1.0).abs() < 1e-6);
        let bad = FmmArgs {
            goal: (5, 5),
            ..args
        };
        assert!(run_fmm_command(&bad).is_err());
        assert!(Npy::parse(b"not npy").is_err());
        assert_eq!(parse_cell("3, 4"), Ok((3, 4)));
        assert!(parse_cell("3").is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
