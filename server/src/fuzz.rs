//! Fuzz targets that run on stable Rust: seeded random inputs, mostly mutations of valid
//! ones, fed to the code that reads what tenants, models and operators send. A case passes
//! when it returns, accepted or refused; a panic is a failure, caught and counted.
//!
//! `lavira-server fuzz --target <name> --cases N [--seed S]` runs one target; the unit
//! tests run each for a few hundred cases. A failing case is reproduced by its seed and
//! case number (each case draws from its own generator, seeded from both).
use crate::config::EpisodeDefaults;
use crate::episode_config::{self, EpisodeConfig};
use crate::vision_action::BoxConvention;
use lavira_proto::v1 as pb;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    /// `observation::decode`: poses, view lists, JPEG/PNG/raw images and depth.
    Observation,
    /// Model answers: JSON extraction, both stages' validation, every box convention.
    ModelAnswer,
    /// The HTTP JSON mapping of `CreateEpisode` and `Observe`, then their validation.
    HttpJson,
    /// `Settings::from_toml` with environment overrides.
    Config,
    /// `observation::decode` of small JPEGs (baseline, progressive, with restart markers)
    /// and PNGs (RGB, 16-bit depth) cut at every byte, each cut sent bare, with the end
    /// marker appended and with more bytes and the end marker: every case must be refused
    /// (case `n` is cut `n` modulo their number, so `--cases` at least that covers all).
    Truncation,
}

impl Target {
    /// A target whose every case must be refused: one accepted is a failure.
    pub fn refuses_every_case(self) -> bool {
        self == Target::Truncation
    }
}

pub const TARGETS: [Target; 5] = [
    Target::Observation,
    Target::ModelAnswer,
    Target::HttpJson,
    Target::Config,
    Target::Truncation,
];

#[derive(Debug)]
pub struct Report {
    pub target: Target,
    pub cases: u64,
    /// Cases the code under test accepted (the rest were refused with an error).
    pub accepted: u64,
    pub panics: u64,
    /// The first panic: its case number and message.
    pub first_panic: Option<(u64, String)>,
    pub elapsed: Duration,
}

/// Runs `cases` cases of `target` from `seed`.
pub fn run(target: Target, cases: u64, seed: u64) -> Result<Report, String> {
    let seeds = Seeds::new()?;
    let started = Instant::now();
    let mut report = Report {
        target,
        cases,
        accepted: 0,
        panics: 0,
        first_panic: None,
        elapsed: Duration::ZERO,
    };
    for case in 0..cases {
        let mut rng = StdRng::seed_from_u64(seed ^ case.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let outcome = catch_unwind(AssertUnwindSafe(|| match target {
            Target::Observation => observation_case(&mut rng, &seeds),
            Target::ModelAnswer => model_answer_case(&mut rng),
            Target::HttpJson => http_json_case(&mut rng, &seeds),
            Target::Config => config_case(&mut rng),
            Target::Truncation => truncation_case(case, &seeds),
        }));
        match outcome {
            Ok(true) => report.accepted += 1,
            Ok(false) => {}
            Err(payload) => {
                report.panics += 1;
                if report.first_panic.is_none() {
                    let message = payload
                        .downcast_ref::<&str>()
                        .map(|s| (*s).to_string())
                        .or_else(|| payload.downcast_ref::<String>().cloned())
                        .unwrap_or_default();
                    report.first_panic = Some((case, message));
                }
            }
        }
    }
    report.elapsed = started.elapsed();
    Ok(report)
}

/// Valid inputs the mutations start from.
struct Seeds {
    config: EpisodeConfig,
    jpeg: Vec<u8>,
    png_rgb: Vec<u8>,
    png_depth: Vec<u8>,
    create_json: String,
    observe_json: String,
    /// Whole images for the truncation target: the file, whether it is the depth image,
    /// and how many bytes at its end may go without losing image data (the end marker).
    whole: Vec<(pb::ImageEncoding, Vec<u8>, bool, usize)>,
}

const W: u32 = 16;
const H: u32 = 12;

impl Seeds {
    fn new() -> Result<Self, String> {
        let create = pb::CreateEpisodeRequest {
            instruction: "walk past the sofa and stop at the door".into(),
            rig: Some(pb::CameraRig {
                views: ["front", "left"]
                    .iter()
                    .map(|n| pb::CameraView {
                        name: (*n).into(),
                        width: Some(W),
                        height: Some(H),
                        ..Default::default()
                    })
                    .collect(),
                ..Default::default()
            }),
            ground_truth: Some(pb::GroundTruth {
                goal: Some(pb::Point2 { x: 1.0, y: 2.0 }),
                reference_path: vec![pb::Point2 { x: 0.0, y: 0.0 }; 3],
                geodesic_start_distance_m: Some(2.5),
            }),
            labels: [("dataset".to_string(), "r2r".to_string())].into(),
            ..Default::default()
        };
        let config = episode_config::resolve(create.clone(), &EpisodeDefaults::default())
            .map_err(|e| format!("the seed episode is refused: {e}"))?
            .1;
        let px: Vec<u8> = (0..W * H * 3).map(|i| (i * 37 % 251) as u8).collect();
        let rgb = image::RgbImage::from_raw(W, H, px).unwrap_or_default();
        let encode = |img: image::DynamicImage, format| {
            let mut out = std::io::Cursor::new(Vec::new());
            img.write_to(&mut out, format)
                .map(|()| out.into_inner())
                .unwrap_or_default()
        };
        let jpeg = encode(rgb.clone().into(), image::ImageFormat::Jpeg);
        let png_rgb = encode(rgb.into(), image::ImageFormat::Png);
        let depth: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
            image::ImageBuffer::from_fn(W, H, |x, y| image::Luma([(1000 + x * 10 + y) as u16]));
        let png_depth = encode(depth.into(), image::ImageFormat::Png);
        let observe = pb::ObserveRequest {
            episode_id: "0123456789abcdef0123456789abcdef".into(),
            pose: Some(pb::Pose {
                x: 1.0,
                y: -0.5,
                yaw: 0.3,
            }),
            timestamp_s: 12.5,
            views: vec![pb::ViewImages {
                name: "front".into(),
                rgb: Some(image_msg(pb::ImageEncoding::Jpeg, jpeg.clone())),
                depth: Some(image_msg(pb::ImageEncoding::Png, png_depth.clone())),
            }],
            sequence: Some(3),
        };
        let jpeg_encoded = |progressive: bool, restart: u16| {
            let mut out = Vec::new();
            let mut e = jpeg_encoder::Encoder::new(&mut out, 90);
            e.set_progressive(progressive);
            e.set_restart_interval(restart);
            let px: Vec<u8> = (0..W * H * 3).map(|i| (i * 53 % 241) as u8).collect();
            e.encode(&px, W as u16, H as u16, jpeg_encoder::ColorType::Rgb)
                .map(|()| out)
                .map_err(|e| format!("encoding a seed JPEG: {e}"))
        };
        let iend = 12;
        let whole = vec![
            (pb::ImageEncoding::Jpeg, jpeg.clone(), false, 2),
            (pb::ImageEncoding::Jpeg, jpeg_encoded(false, 1)?, false, 2),
            (pb::ImageEncoding::Jpeg, jpeg_encoded(true, 0)?, false, 2),
            (pb::ImageEncoding::Png, png_rgb.clone(), false, iend),
            (pb::ImageEncoding::Png, png_depth.clone(), true, iend),
        ];
        Ok(Self {
            whole,
            config,
            create_json: serde_json::to_string(&create).map_err(|e| e.to_string())?,
            observe_json: serde_json::to_string(&observe).map_err(|e| e.to_string())?,
            jpeg,
            png_rgb,
            png_depth,
        })
    }
}

fn image_msg(encoding: pb::ImageEncoding, data: Vec<u8>) -> pb::Image {
    pb::Image {
        encoding: encoding as i32,
        width: W,
        height: H,
        data,
    }
}

/// Byte-level mutations: flips, overwrites with interesting bytes, cuts, splices,
/// insertions, repeats. Few per case, so most inputs stay close to valid.
fn mutate_bytes(rng: &mut StdRng, data: &mut Vec<u8>) {
    const INTERESTING: [u8; 8] = [0x00, 0xFF, 0x7F, 0x80, 0x01, 0xD9, 0xD8, 0x0A];
    for _ in 0..rng.random_range(0..4) {
        let len = data.len();
        match rng.random_range(0..7) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                data[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                data[i] = INTERESTING[rng.random_range(0..INTERESTING.len())];
            }
            2 => data.truncate(rng.random_range(0..=len)),
            3 => {
                let n = rng.random_range(1..16);
                data.extend((0..n).map(|_| rng.random::<u8>()));
            }
            4 if len > 0 => {
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..8);
                for _ in 0..n {
                    data.insert(i, rng.random());
                }
            }
            5 if len > 4 => {
                // Four bytes at once: lengths and sizes in headers.
                let i = rng.random_range(0..len - 4);
                let v: u32 = match rng.random_range(0..4) {
                    0 => 0,
                    1 => u32::MAX,
                    2 => rng.random_range(0..100_000),
                    _ => rng.random(),
                };
                data[i..i + 4].copy_from_slice(&v.to_be_bytes());
            }
            6 if len > 2 => {
                let a = rng.random_range(0..len);
                let b = rng.random_range(a..len);
                let chunk = data[a..b].to_vec();
                let at = rng.random_range(0..=data.len());
                data.splice(at..at, chunk);
            }
            _ => {}
        }
    }
}

/// Text mutations: the byte mutations kept to valid UTF-8, plus tokens of the grammar.
fn mutate_text(rng: &mut StdRng, text: &str, tokens: &[&str]) -> String {
    let mut s = text.to_string();
    for _ in 0..rng.random_range(0..4) {
        let at = floor_char(&s, rng.random_range(0..=s.len()));
        match rng.random_range(0..4) {
            0 => s.insert_str(at, tokens[rng.random_range(0..tokens.len())]),
            1 => {
                let end = floor_char(&s, rng.random_range(at..=s.len()));
                s.replace_range(at..end, "");
            }
            2 => s.truncate(at),
            _ => {
                let mut bytes = s.clone().into_bytes();
                mutate_bytes(rng, &mut bytes);
                s = String::from_utf8_lossy(&bytes).into_owned();
            }
        }
    }
    s
}

fn floor_char(s: &str, mut i: usize) -> usize {
    while i > 0 && !s.is_char_boundary(i) {
        i -= 1;
    }
    i.min(s.len())
}

fn some_f64(rng: &mut StdRng) -> f64 {
    const SPECIAL: [f64; 8] = [
        0.0,
        -0.0,
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::MAX,
        1e-300,
        -1.0,
    ];
    if rng.random_bool(0.05) {
        SPECIAL[rng.random_range(0..SPECIAL.len())]
    } else {
        rng.random_range(-2000.0..2000.0)
    }
}

fn some_side(rng: &mut StdRng) -> u32 {
    match rng.random_range(0..6) {
        0 => 0,
        1 => u32::MAX,
        2 => rng.random_range(0..20_000),
        _ => {
            if rng.random() {
                W
            } else {
                H
            }
        }
    }
}

fn some_image(rng: &mut StdRng, seeds: &Seeds, depth: bool) -> pb::Image {
    let raw = |bpp: u32| vec![0x11u8; (W * H * bpp) as usize];
    // Mostly an encoding this kind of image allows, so cases get past the first checks.
    let (encoding, mut data) = match (depth, rng.random_range(0..8)) {
        (false, 0..=2) => (pb::ImageEncoding::Jpeg, seeds.jpeg.clone()),
        (false, 3..=4) => (pb::ImageEncoding::Png, seeds.png_rgb.clone()),
        (false, 5) => (pb::ImageEncoding::Rgb8, raw(3)),
        (true, 0..=2) => (pb::ImageEncoding::Png, seeds.png_depth.clone()),
        (true, 3..=4) => (pb::ImageEncoding::DepthU16, raw(2)),
        (true, 5) => (pb::ImageEncoding::DepthF32, raw(4)),
        (_, 6) => (pb::ImageEncoding::Png, seeds.png_rgb.clone()),
        _ => (pb::ImageEncoding::Jpeg, seeds.png_depth.clone()),
    };
    if rng.random_bool(0.6) {
        mutate_bytes(rng, &mut data);
    }
    let (width, height) = if rng.random_bool(0.9) {
        (W, H)
    } else {
        (some_side(rng), some_side(rng))
    };
    pb::Image {
        encoding: if rng.random_bool(0.02) {
            rng.random()
        } else {
            encoding as i32
        },
        width,
        height,
        data,
    }
}

fn observation_case(rng: &mut StdRng, seeds: &Seeds) -> bool {
    let mut views = Vec::new();
    for _ in 0..rng.random_range(0..=2) {
        let name = ["front", "left", "right", "", "front", "left"][rng.random_range(0..6)];
        let rgb = rng.random_bool(0.98).then(|| some_image(rng, seeds, false));
        let depth = rng.random_bool(0.98).then(|| some_image(rng, seeds, true));
        views.push(pb::ViewImages {
            name: name.into(),
            rgb,
            depth,
        });
    }
    let req = pb::ObserveRequest {
        episode_id: "e".into(),
        pose: rng.random_bool(0.95).then(|| pb::Pose {
            x: some_f64(rng),
            y: some_f64(rng),
            yaw: some_f64(rng),
        }),
        timestamp_s: some_f64(rng),
        views,
        sequence: rng.random_bool(0.5).then(|| rng.random()),
    };
    crate::observation::decode(req, &seeds.config).is_ok()
}

/// What may follow a cut: nothing, the end marker, or more bytes and the end marker.
fn truncation_tails(encoding: pb::ImageEncoding) -> [Vec<u8>; 3] {
    match encoding {
        pb::ImageEncoding::Jpeg => [vec![], vec![0xFF, 0xD9], vec![0, 0, 0, 0, 0xFF, 0xD9]],
        _ => {
            const IEND: [u8; 12] = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];
            // An empty IDAT chunk before the IEND: more "image data" of nothing.
            const EMPTY_IDAT: [u8; 12] =
                [0, 0, 0, 0, b'I', b'D', b'A', b'T', 0x35, 0xAF, 0x06, 0x1E];
            [vec![], IEND.to_vec(), [EMPTY_IDAT, IEND].concat()]
        }
    }
}

/// Cases of the truncation target: every cut of every seed image, with each tail.
pub fn truncation_cases() -> Result<u64, String> {
    let seeds = Seeds::new()?;
    Ok(seeds
        .whole
        .iter()
        .map(|(_, data, _, tail)| 3 * (data.len() - tail) as u64)
        .sum())
}

/// `observation::decode` of one view whose RGB (or, with `depth`, depth) image is `image`
/// and whose other image is raw and valid.
fn decode_one_image(
    image: pb::Image,
    depth: bool,
    seeds: &Seeds,
) -> Result<crate::observation::Observation, crate::error::ServiceError> {
    let raw_rgb = image_msg(pb::ImageEncoding::Rgb8, vec![9; (W * H * 3) as usize]);
    let raw_depth = image_msg(pb::ImageEncoding::DepthU16, vec![9; (W * H * 2) as usize]);
    let (rgb, depth) = if depth {
        (raw_rgb, image)
    } else {
        (image, raw_depth)
    };
    let req = pb::ObserveRequest {
        episode_id: "e".into(),
        pose: Some(pb::Pose::default()),
        timestamp_s: 1.0,
        views: vec![pb::ViewImages {
            name: "front".into(),
            rgb: Some(rgb),
            depth: Some(depth),
        }],
        sequence: None,
    };
    crate::observation::decode(req, &seeds.config)
}

fn truncation_case(case: u64, seeds: &Seeds) -> bool {
    let total: u64 = seeds
        .whole
        .iter()
        .map(|(_, data, _, tail)| 3 * (data.len() - tail) as u64)
        .sum();
    let mut n = case % total.max(1);
    for (encoding, data, depth, tail) in &seeds.whole {
        let cuts = (data.len() - tail) as u64;
        if n >= 3 * cuts {
            n -= 3 * cuts;
            continue;
        }
        let (cut, tail_kind) = ((n / 3) as usize, (n % 3) as usize);
        let mut cut_file = data[..cut].to_vec();
        cut_file.extend_from_slice(&truncation_tails(*encoding)[tail_kind]);
        return decode_one_image(image_msg(*encoding, cut_file), *depth, seeds).is_ok();
    }
    false
}

const JSON_TOKENS: [&str; 22] = [
    "{",
    "}",
    "[",
    "]",
    ",",
    ":",
    "\"",
    "null",
    "true",
    "-",
    "1e308",
    "-1e999",
    "0.5",
    "18446744073709551616",
    "\"bbox_2d\"",
    "\"point_2d\"",
    "\"action\"",
    "\"navigate left\"",
    "\"backtrack W3\"",
    "```json\n",
    "\n```",
    "\u{1F600}",
];

fn model_answer_case(rng: &mut StdRng) -> bool {
    const SEEDS: [&str; 6] = [
        r#"{"progress": "at the hall", "reasoning": "the door is left", "action": "navigate", "direction": "left"}"#,
        r#"Sure! ```json
{"action": "backtrack", "waypoint_id": 2, "progress": "", "reasoning": "dead end",}
```"#,
        r#"{"action": "stop", "progress": "arrived", "reasoning": "the goal is here"}"#,
        r#"{"bbox_2d": [120, 340, 560, 990], "description": "the doorway", "decision": "NAVIGATE"}"#,
        r#"[{"bbox_2d": [0.1, 0.2, 0.3, 0.9], "point_2d": [0.2, 0.8], "decision": "stop"}]"#,
        r#"The box is {"bbox": ["12", 40, 300.5, 200], "point_2d": [150, 180]} as asked."#,
    ];
    let seed = SEEDS[rng.random_range(0..SEEDS.len())];
    let text = mutate_text(rng, seed, &JSON_TOKENS);
    let Ok(v) = crate::model::structured::extract_json(&text) else {
        return false;
    };
    let directions: Vec<String> = ["front", "left", "right", "back"]
        .iter()
        .take(rng.random_range(0..=4))
        .map(|s| (*s).to_string())
        .collect();
    let ids: Vec<u32> = (0..rng.random_range(0..4)).collect();
    let language = crate::language_action::validate(&v, &directions, &ids, true).is_ok();
    let want_point = rng.random();
    let Ok(answer) = crate::vision_action::validate(&v, want_point) else {
        return language;
    };
    // Image sizes as the service has them (1..=4096); the resize bounds as profiles allow.
    let mut side = || rng.random_range(1..=4096u32);
    let sent = (side(), side());
    let original = (side(), side());
    let min_pixels = rng.random_range(1..=1_000_000u64);
    let max_pixels = rng.random_range(min_pixels..=50_000_000u64);
    let mut ok = language;
    for convention in [
        BoxConvention::QwenResizedAbsolute {
            min_pixels,
            max_pixels,
        },
        BoxConvention::Normalized1000Xyxy,
        BoxConvention::Normalized1000Yxyx,
        BoxConvention::Normalized1Xyxy,
        BoxConvention::AbsoluteXyxy,
    ] {
        ok |= crate::vision_action::to_original(answer.raw_box, convention, sent, original).is_ok();
        if let Some(p) = answer.raw_point {
            ok |= crate::vision_action::point_to_original(p, convention, sent, original).is_ok();
        }
    }
    ok
}

fn http_json_case(rng: &mut StdRng, seeds: &Seeds) -> bool {
    let create = rng.random();
    let seed = if create {
        &seeds.create_json
    } else {
        &seeds.observe_json
    };
    let body = bytes::Bytes::from(mutate_text(rng, seed, &JSON_TOKENS));
    if create {
        crate::transport::http::parse_json::<pb::CreateEpisodeRequest>(&body)
            .and_then(|req| episode_config::resolve(req, &EpisodeDefaults::default()))
            .is_ok()
    } else {
        crate::transport::http::parse_json::<pb::ObserveRequest>(&body)
            .and_then(|req| crate::observation::decode(req, &seeds.config))
            .is_ok()
    }
}

fn config_case(rng: &mut StdRng) -> bool {
    const SEED: &str = r#"grpc_addr = "127.0.0.1:6000"
http_addr = "127.0.0.1:7000"
max_message_bytes = 1048576
shutdown_grace_s = 5.0
episode_idle_s = 600.0

[episode_defaults]
max_decisions = 20
max_steps = 500
max_wall_time_s = 1800.0

[[tenants]]
id = "lab"
api_key_sha256 = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
max_open_episodes = 4
daily_usd = 5.0
"#;
    const TOKENS: [&str; 16] = [
        "\n[episode_defaults]\n",
        "\n[[tenants]]\nid = \"x\"\n",
        " = ",
        "\"",
        "[",
        "]",
        "nan",
        "-inf",
        "1e400",
        "-1",
        "18446744073709551615",
        "\nmax_message_bytes = 0\n",
        "\nshutdown_grace_s = 1e300\n",
        "\napi_key_env = \"K\"\n",
        "\"\"\"",
        "#",
    ];
    const KEYS: [&str; 7] = [
        "LAVIRA_MAX_MESSAGE_BYTES",
        "LAVIRA_EPISODE_DEFAULTS__MAX_STEPS",
        "LAVIRA_EPISODE_DEFAULTS__MAX_WALL_TIME_S",
        "LAVIRA_SHUTDOWN_GRACE_S",
        "LAVIRA_GRPC_ADDR",
        "LAVIRA_A__B__C",
        "LAVIRA_",
    ];
    const VALUES: [&str; 8] = ["0", "-5", "nan", "inf", "[1, 2]", "{a = 1}", "x", "1e999"];
    let text = mutate_text(rng, SEED, &TOKENS);
    let env: Vec<(String, String)> = (0..rng.random_range(0..3))
        .map(|_| {
            (
                KEYS[rng.random_range(0..KEYS.len())].to_string(),
                VALUES[rng.random_range(0..VALUES.len())].to_string(),
            )
        })
        .collect();
    crate::config::Settings::from_toml("fuzz.toml", &text, env).is_ok()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A few hundred cases per target in the normal test run; the command runs more.
    #[test]
    fn every_target_runs_without_panics() {
        for target in TARGETS.into_iter().filter(|t| !t.refuses_every_case()) {
            let report = run(target, 300, 1).unwrap();
            assert_eq!(report.panics, 0, "{report:?}");
            assert!(
                report.accepted > 0 && report.accepted < report.cases,
                "mutations both accepted and refused: {report:?}"
            );
        }
    }

    /// Every cut of every seed image, bare or with an end marker appended: none accepted,
    /// while the whole images are.
    #[test]
    fn no_cut_image_is_accepted() {
        let cases = truncation_cases().unwrap();
        assert!(cases > 1000, "{cases}");
        let report = run(Target::Truncation, cases, 1).unwrap();
        assert_eq!((report.accepted, report.panics), (0, 0), "{report:?}");
        let seeds = Seeds::new().unwrap();
        for (encoding, data, depth, _) in &seeds.whole {
            decode_one_image(image_msg(*encoding, data.clone()), *depth, &seeds).unwrap();
        }
    }
}
