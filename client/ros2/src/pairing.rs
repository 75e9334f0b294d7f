//! Pairing the streams of one observation by their stamps: per view a colour and a depth
//! image, and the robot's pose, each within the configured tolerance of the reference (the
//! first view's colour image), and none of them stale. What is missing is said by name, so
//! the log and the status say which topic to look at.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// How many messages of each stream are kept to pair from.
const KEEP: usize = 8;

/// One received message: its header stamp (seconds) and when it arrived.
#[derive(Debug, Clone)]
pub struct Stamped<T> {
    pub stamp: f64,
    pub received: Instant,
    pub value: T,
}

/// The last few messages of one stream, oldest first.
#[derive(Debug)]
pub struct Stream<T> {
    /// e.g. `view front depth (/camera/front/depth)`.
    pub label: String,
    samples: VecDeque<Stamped<T>>,
}

impl<T> Stream<T> {
    pub fn new(label: String) -> Stream<T> {
        Stream {
            label,
            samples: VecDeque::with_capacity(KEEP),
        }
    }

    pub fn push(&mut self, stamp: f64, received: Instant, value: T) {
        if self.samples.len() == KEEP {
            self.samples.pop_front();
        }
        // Kept in stamp order even if messages arrive out of order.
        let at = self
            .samples
            .iter()
            .rposition(|s| s.stamp <= stamp)
            .map_or(0, |i| i + 1);
        self.samples.insert(
            at,
            Stamped {
                stamp,
                received,
                value,
            },
        );
    }

    pub fn newest(&self) -> Option<&Stamped<T>> {
        self.samples.back()
    }

    /// The messages, newest first.
    pub fn newest_first(&self) -> impl Iterator<Item = &Stamped<T>> {
        self.samples.iter().rev()
    }

    /// The message nearest in stamp to `stamp`.
    pub fn nearest(&self, stamp: f64) -> Option<&Stamped<T>> {
        self.samples
            .iter()
            .min_by(|a, b| (a.stamp - stamp).abs().total_cmp(&(b.stamp - stamp).abs()))
    }

    /// Forgets everything (e.g. after a message that could not be used).
    pub fn clear(&mut self) {
        self.samples.clear();
    }
}

/// Why no observation can be put together now.
#[derive(Debug, Clone, PartialEq)]
pub enum Missing {
    /// The stream never delivered a message.
    NoMessage { stream: String },
    /// Its last message arrived `age` ago.
    Stale { stream: String, age: Duration },
    /// Its nearest message is `offset_s` away from the reference stamp.
    Unpaired { stream: String, offset_s: f64 },
}

impl Missing {
    pub fn stream(&self) -> &str {
        match self {
            Missing::NoMessage { stream }
            | Missing::Stale { stream, .. }
            | Missing::Unpaired { stream, .. } => stream,
        }
    }
}

impl std::fmt::Display for Missing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Missing::NoMessage { stream } => write!(f, "{stream}: no message received yet"),
            Missing::Stale { stream, age } => {
                write!(
                    f,
                    "{stream}: stale, last message {:.1} s ago",
                    age.as_secs_f64()
                )
            }
            Missing::Unpaired { stream, offset_s } => write!(
                f,
                "{stream}: no message within the pairing tolerance (nearest {:.3} s away)",
                offset_s
            ),
        }
    }
}

/// The stream that must be fresh and, when a reference stamp is given, near it.
pub fn check<T>(
    stream: &Stream<T>,
    reference: Option<f64>,
    tolerance_s: f64,
    stale_after: Duration,
    now: Instant,
) -> Result<&Stamped<T>, Missing> {
    let Some(newest) = stream.newest() else {
        return Err(Missing::NoMessage {
            stream: stream.label.clone(),
        });
    };
    let age = now.saturating_duration_since(newest.received);
    if age > stale_after {
        return Err(Missing::Stale {
            stream: stream.label.clone(),
            age,
        });
    }
    let Some(reference) = reference else {
        return Ok(newest);
    };
    match stream.nearest(reference) {
        Some(s) if (s.stamp - reference).abs() <= tolerance_s => Ok(s),
        Some(s) => Err(Missing::Unpaired {
            stream: stream.label.clone(),
            offset_s: (s.stamp - reference).abs(),
        }),
        None => Err(Missing::NoMessage {
            stream: stream.label.clone(),
        }),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_message_within_tolerance_pairs() {
        let t0 = Instant::now();
        let mut s = Stream::new("view front depth (/d)".into());
        for (i, stamp) in [1.0, 1.2, 1.1, 1.4].into_iter().enumerate() {
            s.push(stamp, t0, i);
        }
        let stale = Duration::from_secs(1);
        assert_eq!(check(&s, Some(1.19), 0.05, stale, t0).unwrap().value, 1);
        assert_eq!(s.newest().unwrap().stamp, 1.4);
        let e = check(&s, Some(1.3), 0.05, stale, t0).unwrap_err();
        assert!(matches!(e, Missing::Unpaired { .. }), "{e:?}");
        assert!(
            e.to_string()
                .starts_with("view front depth (/d): no message within"),
            "{e}"
        );
    }

    #[test]
    fn silence_and_staleness_are_named() {
        let t0 = Instant::now();
        let mut s: Stream<()> = Stream::new("pose (/odom)".into());
        let stale = Duration::from_millis(500);
        let e = check(&s, None, 0.05, stale, t0).unwrap_err();
        assert_eq!(e.to_string(), "pose (/odom): no message received yet");
        s.push(1.0, t0, ());
        assert!(check(&s, None, 0.05, stale, t0).is_ok());
        let e = check(&s, None, 0.05, stale, t0 + Duration::from_secs(2)).unwrap_err();
        assert_eq!(e.to_string(), "pose (/odom): stale, last message 2.0 s ago");
        assert_eq!(e.stream(), "pose (/odom)");
    }

    #[test]
    fn only_the_newest_few_are_kept() {
        let t0 = Instant::now();
        let mut s = Stream::new("x".into());
        for i in 0..20 {
            s.push(f64::from(i), t0, i);
        }
        assert_eq!(s.nearest(0.0).unwrap().value, 20 - KEEP as i32);
    }
}
