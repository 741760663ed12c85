//! Sequence numbers from the network: one forged or corrupted number must never wedge a stream.
//! A number that jumps by more than a bound (forward or back) is an outlier until the next
//! sample continues from it, as the edge already treats its serial counter.

/// What a sample's `(epoch, seq)` is to its stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqStep {
    /// The first sample, or the next one (seq + 1).
    Next,
    /// A new epoch, a gap within the bound, or a confirmed jump: accepted, and what follows is
    /// discontinuous with what came before.
    Gap,
    /// Seen already, or older than the last within the bound: refused.
    Duplicate,
    /// Jumped by more than the bound: refused until the next sample confirms it.
    Outlier,
}

/// The last accepted `(epoch, seq)` of one stream.
#[derive(Debug, Clone, Copy)]
pub struct SeqGuard {
    last: Option<(u32, u64)>,
    /// A jump not confirmed yet.
    pending: Option<(u32, u64)>,
    max_jump: u64,
}

impl SeqGuard {
    /// A guard that takes jumps of up to `max_jump` at once.
    pub fn new(max_jump: u64) -> Self {
        Self {
            last: None,
            pending: None,
            max_jump: max_jump.max(1),
        }
    }

    /// The last accepted `(epoch, seq)`.
    pub fn last(&self) -> Option<(u32, u64)> {
        self.last
    }

    /// Judges the next sample and, when it is accepted, makes it the last.
    pub fn check(&mut self, epoch: u32, seq: u64) -> SeqStep {
        let Some((e, q)) = self.last else {
            self.accept(epoch, seq);
            return SeqStep::Next;
        };
        if e != epoch {
            // A new epoch (a board reset, a reconnect) starts afresh whatever its number.
            self.accept(epoch, seq);
            return SeqStep::Gap;
        }
        if seq == q.wrapping_add(1) && seq != 0 {
            self.accept(epoch, seq);
            return SeqStep::Next;
        }
        let far = seq.abs_diff(q) > self.max_jump;
        if !far {
            if seq <= q {
                return SeqStep::Duplicate;
            }
            self.accept(epoch, seq);
            return SeqStep::Gap;
        }
        if self.pending == Some((epoch, seq.wrapping_sub(1))) && seq != 0 {
            // Two samples in a row agree on the new numbering: a real jump.
            self.accept(epoch, seq);
            return SeqStep::Gap;
        }
        self.pending = Some((epoch, seq));
        SeqStep::Outlier
    }

    fn accept(&mut self, epoch: u32, seq: u64) {
        self.last = Some((epoch, seq));
        self.pending = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_forged_number_does_not_wedge_the_stream() {
        let mut g = SeqGuard::new(1000);
        assert_eq!(g.check(0, 10), SeqStep::Next);
        assert_eq!(g.check(0, 11), SeqStep::Next);
        assert_eq!(g.check(0, u64::MAX), SeqStep::Outlier);
        assert_eq!(g.check(0, 12), SeqStep::Next);
        assert_eq!(g.check(0, 12), SeqStep::Duplicate);
        assert_eq!(g.check(0, 5), SeqStep::Duplicate);
        assert_eq!(g.check(0, 20), SeqStep::Gap);
        assert_eq!(g.last(), Some((0, 20)));
    }

    #[test]
    fn a_real_jump_is_taken_once_the_next_sample_confirms_it() {
        let mut g = SeqGuard::new(1000);
        g.check(0, 10);
        assert_eq!(g.check(0, 50_000), SeqStep::Outlier);
        assert_eq!(g.check(0, 50_001), SeqStep::Gap);
        assert_eq!(g.check(0, 50_002), SeqStep::Next);
        // Backwards too (a counter restarted without a new epoch).
        assert_eq!(g.check(0, 3), SeqStep::Outlier);
        assert_eq!(g.check(0, 4), SeqStep::Gap);
        // A new epoch is taken at once.
        assert_eq!(g.check(1, u64::MAX), SeqStep::Gap);
        assert_eq!(g.check(1, 0), SeqStep::Outlier);
    }
}
