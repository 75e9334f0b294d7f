//! The bucket queue of the march: a ring of buckets 1/32 cell wide, O(1) push and pop.
//!
//! Valid because Fast Marching accepts values in non-decreasing order and every tentative
//! value lies within about one cell of the front (see [`BUCKETS`]).

/// Width of one queue bucket, in cells. Cells whose values differ by less than this may
/// be accepted out of order (an "untidy" queue, Yatziv et al. 2006); the error this adds is
/// far below the scheme's own (fixtures match scikit-fmm's exact heap within 0.25 %).
pub(super) const BUCKET_WIDTH: f32 = 1.0 / 32.0;
/// Buckets in the ring. Live keys lie within about 1.2 cells of the front (an update adds
/// at most one cell to a frozen value), so 8 cells of ring never wrap in practice; a key
/// beyond the ring is filed in its last bucket and re-filed when that bucket comes up.
pub(super) const BUCKETS: usize = 256;

/// Absolute bucket number of a non-negative value: `t / BUCKET_WIDTH` rounded to the
/// nearest integer by adding 2²³ (the float's mantissa then holds the integer), cheaper
/// than a saturating cast. Exact up to 2²³ buckets (262 144 cells); larger values and
/// `+inf` give numbers beyond the ring, filed in its last bucket.
#[inline(always)]
pub(super) fn bucket_of(t: f32) -> u32 {
    (t * (1.0 / BUCKET_WIDTH) + 8_388_608.0)
        .to_bits()
        .wrapping_sub(0x4b00_0000)
}

/// One bucket: `items[..len]` are live (`items` is reused storage, grown on demand).
#[derive(Debug, Clone, Default)]
struct Bucket {
    items: Vec<u32>,
    len: usize,
}

/// O(1) monotone bucket queue of cell indices: a ring of buckets of width
/// [`BUCKET_WIDTH`] starting at the current minimum's bucket. Entries carry no key; the
/// solver re-reads the cell's value when it pops one, so an update that keeps a cell in
/// its bucket files nothing. A bucket is drained first in, first out: the entry popped
/// next was filed long ago, so the processor can start on the next cell while the
/// current one's updates are still being computed (last in, first out would make every
/// step wait for the previous step's push).
#[derive(Debug, Clone)]
pub(super) struct BucketQueue {
    buckets: Box<[Bucket; BUCKETS]>,
    /// Absolute bucket number of the ring's first slot (the current minimum's).
    pub(super) current: u32,
    pub(super) pushed: usize,
    popped: usize,
}

impl Default for BucketQueue {
    fn default() -> Self {
        Self {
            buckets: Box::new(std::array::from_fn(|_| Bucket {
                items: vec![0; 16],
                len: 0,
            })),
            current: 0,
            pushed: 0,
            popped: 0,
        }
    }
}

impl BucketQueue {
    pub(super) fn clear(&mut self) {
        for b in self.buckets.iter_mut() {
            b.len = 0;
        }
        self.current = 0;
        self.pushed = 0;
        self.popped = 0;
    }

    /// Files `value` under absolute bucket `q`; buckets behind the front go to the current
    /// one, buckets beyond the ring to its last one.
    #[inline(always)]
    pub(super) fn push(&mut self, q: u32, value: u32) {
        let q = q.clamp(
            self.current,
            self.current.saturating_add(BUCKETS as u32 - 1),
        );
        let b = &mut self.buckets[q as usize % BUCKETS];
        if b.len >= b.items.len() {
            let grown = (b.items.len() * 2).max(16);
            b.items.resize(grown, 0);
        }
        debug_assert!(b.len < b.items.len(), "bucket storage grown just above");
        if let Some(slot) = b.items.get_mut(b.len) {
            *slot = value;
            b.len += 1;
            self.pushed += 1;
        }
    }

    /// Moves the current bucket's entries into `out` (its first `n` items; `n` returned)
    /// and leaves the bucket empty, its storage swapped with `out`'s.
    #[inline(always)]
    pub(super) fn take_current(&mut self, out: &mut Vec<u32>) -> usize {
        let b = &mut self.buckets[self.current as usize % BUCKETS];
        let n = b.len;
        if n == 0 {
            return 0;
        }
        std::mem::swap(&mut b.items, out);
        b.len = 0;
        self.popped += n;
        n
    }

    /// Moves past the drained current bucket to the next one holding entries; `false` if
    /// the queue is empty.
    pub(super) fn advance(&mut self) -> bool {
        if self.pushed == self.popped {
            return false;
        }
        loop {
            self.buckets[self.current as usize % BUCKETS].len = 0;
            self.current = self.current.wrapping_add(1);
            if self.buckets[self.current as usize % BUCKETS].len > 0 {
                return true;
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The next entry in bucket order, draining buckets the way the march does.
    fn pop(h: &mut BucketQueue, taken: &mut std::collections::VecDeque<u32>) -> Option<u32> {
        while taken.is_empty() {
            let mut entries = Vec::new();
            let n = h.take_current(&mut entries);
            taken.extend(entries.iter().take(n));
            if n == 0 && !h.advance() {
                return None;
            }
        }
        taken.pop_front()
    }

    #[test]
    fn bucket_queue_pops_in_bucket_order() {
        let mut h = BucketQueue::default();
        let mut taken = std::collections::VecDeque::new();
        let vals = [3.5f32, 0.25, 7.0, 1.0, 1.0, 2.75, 100.0, 0.5];
        for (i, v) in vals.iter().enumerate() {
            h.push(bucket_of(*v), i as u32);
        }
        let mut out = Vec::new();
        while let Some(i) = pop(&mut h, &mut taken) {
            out.push(vals.get(i as usize).copied().unwrap_or(0.75));
            // monotone pushes in between still come out in order
            if out.len() == 2 {
                h.push(bucket_of(0.75), 99);
            }
        }
        // 100 lies beyond the ring: filed in its last bucket, so it comes out last.
        assert_eq!(out, [0.25, 0.5, 0.75, 1.0, 1.0, 2.75, 3.5, 7.0, 100.0]);
        assert_eq!(
            h.current,
            BUCKETS as u32 - 1,
            "ring ends at its last bucket"
        );
    }
}
