//! `lavira-server fmm`: Fast Marching on a grid from a `.npy` file, for side-by-side
//! comparisons with other planners and for debugging maps taken from an episode.
//!
//! Reads a 2-D C-order `.npy` grid (uint8 or bool; also int/float, non-zero =
//! traversable), writes the float32 distance field in cells (+inf = unreachable or
//! blocked) and prints `{"median_ms": …}` for `--repeat` timed solves.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, anyhow, bail};
use npyz::{TypeChar, WriterBuilder};

use super::{FmmOptions, FmmOrder, FmmSolver};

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
    let (rows, cols, cells) = read_grid(&args.grid)?;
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

/// Reads a 2-D C-order `.npy` grid as traversability (1 where the value is non-zero, 0
/// elsewhere): (rows, cols, cells).
pub fn read_grid(path: &Path) -> anyhow::Result<(usize, usize, Vec<u8>)> {
    let npy = open_npy(path)?;
    let (rows, cols) = shape_2d(&npy).with_context(|| format!("parsing {}", path.display()))?;
    let dtype = npy.dtype();
    let npyz::DType::Plain(ty) = &dtype else {
        bail!("{}: unsupported dtype {}", path.display(), dtype.descr());
    };
    let cells = match (ty.type_char(), ty.size_field()) {
        (TypeChar::Bool, 1) => nonzero::<bool>(npy),
        (TypeChar::Uint, 1) => nonzero::<u8>(npy),
        (TypeChar::Uint, 2) => nonzero::<u16>(npy),
        (TypeChar::Uint, 4) => nonzero::<u32>(npy),
        (TypeChar::Uint, 8) => nonzero::<u64>(npy),
        (TypeChar::Int, 1) => nonzero::<i8>(npy),
        (TypeChar::Int, 2) => nonzero::<i16>(npy),
        (TypeChar::Int, 4) => nonzero::<i32>(npy),
        (TypeChar::Int, 8) => nonzero::<i64>(npy),
        (TypeChar::Float, 4) => nonzero::<f32>(npy),
        (TypeChar::Float, 8) => nonzero::<f64>(npy),
        _ => bail!("{}: unsupported dtype {}", path.display(), dtype.descr()),
    }
    .with_context(|| format!("reading the data of {}", path.display()))?;
    Ok((rows, cols, cells))
}

/// Reads a 2-D C-order float32 `.npy` array (a distance field): (rows, cols, values).
pub fn read_field(path: &Path) -> anyhow::Result<(usize, usize, Vec<f32>)> {
    let npy = open_npy(path)?;
    let (rows, cols) = shape_2d(&npy).with_context(|| format!("parsing {}", path.display()))?;
    let values = npy
        .into_vec::<f32>()
        .with_context(|| format!("reading the data of {}", path.display()))?;
    Ok((rows, cols, values))
}

fn open_npy(path: &Path) -> anyhow::Result<npyz::NpyFile<BufReader<File>>> {
    let file = File::open(path).with_context(|| format!("reading {}", path.display()))?;
    npyz::NpyFile::new(BufReader::new(file)).with_context(|| format!("parsing {}", path.display()))
}

/// The shape of a 2-D C-order array.
fn shape_2d<R: std::io::Read>(npy: &npyz::NpyFile<R>) -> anyhow::Result<(usize, usize)> {
    if npy.order() == npyz::Order::Fortran {
        bail!("Fortran-order arrays are not supported");
    }
    let [rows, cols] = npy.shape()[..] else {
        bail!("expected a 2-D array, got shape {:?}", npy.shape());
    };
    let dim = |d: u64| usize::try_from(d).map_err(|_| anyhow!("shape too large"));
    Ok((dim(rows)?, dim(cols)?))
}

/// 1 where a value differs from zero (`T::default()`), else 0.
fn nonzero<T: npyz::Deserialize + Default + PartialEq>(
    npy: npyz::NpyFile<BufReader<File>>,
) -> std::io::Result<Vec<u8>> {
    let zero = T::default();
    Ok(npy
        .into_vec::<T>()?
        .into_iter()
        .map(|v| u8::from(v != zero))
        .collect())
}

/// Writes a 2-D little-endian float32 `.npy`.
pub fn write_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> anyhow::Result<()> {
    let write = || -> std::io::Result<()> {
        let file = BufWriter::new(File::create(path)?);
        let mut writer = npyz::WriteOptions::new()
            .dtype(npyz::DType::Plain(
                "<f4".parse().map_err(std::io::Error::other)?,
            ))
            .shape(&[rows as u64, cols as u64])
            .writer(file)
            .begin_nd()?;
        writer.extend(data.iter().copied())?;
        writer.finish()
    };
    write().with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trip_and_command() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("f.npy");
        write_npy_f32(&f, 2, 3, &[1.0, 0.0, 2.0, 3.0, f32::INFINITY, 0.5]).unwrap();
        let (rows, cols, values) = read_field(&f).unwrap();
        assert_eq!((rows, cols), (2, 3));
        assert_eq!(values[4], f32::INFINITY);
        let (_, _, t) = read_grid(&f).unwrap();
        assert_eq!(t, vec![1, 0, 1, 1, 1, 1]);

        // The dtypes numpy writes for masks: uint8 and bool.
        fn write<T: npyz::AutoSerialize>(path: &Path, data: Vec<T>) {
            let file = std::fs::File::create(path).unwrap();
            let mut w = npyz::WriteOptions::<T>::new()
                .default_dtype()
                .shape(&[1, data.len() as u64])
                .writer(file)
                .begin_nd()
                .unwrap();
            w.extend(data).unwrap();
            w.finish().unwrap();
        }
        let (u1, b1) = (dir.path().join("u1.npy"), dir.path().join("b1.npy"));
        write(&u1, vec![1u8, 0, 7]);
        write(&b1, vec![true, false, true]);
        assert_eq!(read_grid(&u1).unwrap(), (1, 3, vec![1, 0, 1]));
        assert_eq!(read_grid(&b1).unwrap(), (1, 3, vec![1, 0, 1]));

        let out = dir.path().join("out.npy");
        let args = FmmArgs {
            grid: f.clone(),
            goal: (0, 0),
            out: out.clone(),
            order: 2,
            repeat: 3,
            scalar: false,
        };
        run_fmm_command(&args).unwrap();
        let (_, _, field) = read_field(&out).unwrap();
        assert_eq!(field[0], 0.0);
        assert!(field[1].is_infinite());
        assert!((field[3] - 1.0).abs() < 1e-6);
        let bad = FmmArgs {
            goal: (5, 5),
            ..args.clone()
        };
        assert!(run_fmm_command(&bad).is_err());

        let not_npy = dir.path().join("not.npy");
        std::fs::write(&not_npy, b"not npy").unwrap();
        let err = format!("{:#}", read_grid(&not_npy).unwrap_err());
        assert!(err.contains(&not_npy.display().to_string()), "{err}");
        let missing = FmmArgs {
            grid: dir.path().join("missing.npy"),
            ..args
        };
        let err = format!("{:#}", run_fmm_command(&missing).unwrap_err());
        assert!(err.contains("missing.npy"), "{err}");
        assert_eq!(parse_cell("3, 4"), Ok((3, 4)));
        assert!(parse_cell("3").is_err());
    }
}
