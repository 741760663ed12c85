//! An estimator pool: members found by liveliness (`wakeline/pool/<name>/member/<node>/<weight>`)
//! share the fleet by weighted rendezvous (highest-random-weight) hashing. Each robot goes to the
//! member whose score for it is highest; a member that joins or leaves moves only the robots whose
//! top score it holds or takes (about 1/N of them), and a member's share grows with its weight.
//! Each member also keeps warm windows (no inference) for the robots it ranks second for: it
//! inherits exactly those if their owner dies, and starts estimating them at its next sample.

use std::collections::BTreeMap;

/// A member's capacity weight in thousandths: 1000 is one share.
pub const UNIT_WEIGHT: u32 = 1_000;

/// What a member does with a robot's samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interest {
    /// It owns the robot: windows, inference, estimates.
    Own,
    /// It would inherit the robot if the owner left: windows only, nothing published.
    Warm,
    /// Another member's robot: the sample is dropped.
    Other,
}

/// 64-bit FNV-1a of `robot`, a zero byte and `node`, finished with splitmix64's mixer (FNV alone
/// mixes its last bytes poorly, and node names often differ only there).
fn hash(robot: &str, node: &str) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in robot.bytes().chain([0u8]).chain(node.bytes()) {
        h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
}

/// The member's score for the robot: `-w / ln(u)` with `u` uniform in (0, 1) from the hash.
/// The highest score wins; a member of weight `w` wins a robot with probability `w / Σw`
/// (weighted rendezvous hashing, Schindelhauer & Schomaker 2005).
pub fn score(robot: &str, node: &str, weight: u32) -> f64 {
    let u = ((hash(robot, node) >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    -f64::from(weight) / u.ln()
}

/// The pool as one member sees it: the live members with their weights (this member among them
/// once its token is declared, or as a prospective member while it warms up).
#[derive(Debug, Clone, PartialEq)]
pub struct Shares {
    me: String,
    members: BTreeMap<String, u32>,
    /// Whether this member's token is declared: until then what it would own it only warms.
    live: bool,
}

impl Shares {
    /// A member `me` of weight `weight`, not yet live, alone in the pool.
    pub fn new(me: &str, weight: u32) -> Self {
        let mut members = BTreeMap::new();
        members.insert(me.to_owned(), weight);
        Self {
            me: me.to_owned(),
            members,
            live: false,
        }
    }

    pub fn me(&self) -> &str {
        &self.me
    }

    /// A member's token appeared (or its weight changed).
    pub fn join(&mut self, node: &str, weight: u32) {
        self.members.insert(node.to_owned(), weight);
    }

    /// A member's token went away. This member never leaves its own view: it stays its own
    /// prospective member.
    pub fn leave(&mut self, node: &str) {
        if node != self.me {
            self.members.remove(node);
        }
    }

    /// This member's token is declared: it owns what it wins.
    pub fn go_live(&mut self) {
        self.live = true;
    }

    pub fn is_live(&self) -> bool {
        self.live
    }

    pub fn members(&self) -> &BTreeMap<String, u32> {
        &self.members
    }

    /// The robot's owner and the member that would inherit it (the two highest scores).
    pub fn ranked<'a>(&'a self, robot: &str) -> (Option<&'a str>, Option<&'a str>) {
        let mut first: Option<(&str, f64)> = None;
        let mut second: Option<(&str, f64)> = None;
        for (node, &w) in &self.members {
            let s = score(robot, node, w);
            if first.is_none_or(|(_, f)| s > f) {
                second = first;
                first = Some((node, s));
            } else if second.is_none_or(|(_, f)| s > f) {
                second = Some((node, s));
            }
        }
        (first.map(|f| f.0), second.map(|s| s.0))
    }

    /// The member that owns the robot.
    pub fn owner<'a>(&'a self, robot: &str) -> Option<&'a str> {
        self.ranked(robot).0
    }

    /// What this member does with the robot's samples.
    pub fn interest(&self, robot: &str) -> Interest {
        match self.ranked(robot) {
            (Some(o), _) if o == self.me && self.live => Interest::Own,
            (Some(o), _) if o == self.me => Interest::Warm,
            (_, Some(s)) if s == self.me => Interest::Warm,
            _ => Interest::Other,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robots(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("r{i}")).collect()
    }

    fn pool(nodes: &[(&str, u32)]) -> Shares {
        let mut s = Shares::new(nodes[0].0, nodes[0].1);
        for (n, w) in nodes {
            s.join(n, *w);
        }
        s.go_live();
        s
    }

    fn owners(s: &Shares, robots: &[String]) -> Vec<String> {
        robots
            .iter()
            .map(|r| s.owner(r).expect("an owner").to_owned())
            .collect()
    }

    #[test]
    fn every_member_agrees_on_every_owner() {
        let rs = robots(500);
        let nodes = [("e1", 1000), ("e2", 1000), ("e3", 2000)];
        let views: Vec<Shares> = (0..3)
            .map(|k| {
                let mut rot = nodes.to_vec();
                rot.rotate_left(k);
                pool(&rot)
            })
            .collect();
        for r in &rs {
            let owned: Vec<bool> = views
                .iter()
                .map(|v| v.interest(r) == Interest::Own)
                .collect();
            assert_eq!(owned.iter().filter(|&&o| o).count(), 1, "{r}: {owned:?}");
        }
    }

    #[test]
    fn a_member_leaving_moves_only_its_own_robots_to_their_second() {
        let rs = robots(3000);
        let all = pool(&[("e1", 1000), ("e2", 1000), ("e3", 1000)]);
        let before = owners(&all, &rs);
        let seconds: Vec<String> = rs
            .iter()
            .map(|r| all.ranked(r).1.expect("second").to_owned())
            .collect();
        let mut after = all.clone();
        after.leave("e2");
        let moved = owners(&after, &rs);
        for i in 0..rs.len() {
            if before[i] == "e2" {
                // Inherited by the member that kept its window warm.
                assert_eq!(moved[i], seconds[i], "{}", rs[i]);
            } else {
                assert_eq!(moved[i], before[i], "{} moved needlessly", rs[i]);
            }
        }
        let share = before.iter().filter(|o| *o == "e2").count() as f64 / rs.len() as f64;
        assert!((share - 1.0 / 3.0).abs() < 0.04, "e2 held {share}");
    }

    #[test]
    fn a_member_joining_takes_about_one_nth_and_only_from_others() {
        let rs = robots(4000);
        let three = pool(&[("e1", 1000), ("e2", 1000), ("e3", 1000)]);
        let mut four = three.clone();
        four.join("e4", 1000);
        let (b, a) = (owners(&three, &rs), owners(&four, &rs));
        let moved: Vec<usize> = (0..rs.len()).filter(|&i| b[i] != a[i]).collect();
        assert!(moved.iter().all(|&i| a[i] == "e4"), "only to the newcomer");
        let f = moved.len() as f64 / rs.len() as f64;
        assert!((f - 0.25).abs() < 0.03, "moved {f}");
    }

    #[test]
    fn shares_follow_the_weights() {
        let rs = robots(6000);
        let s = pool(&[("cpu-1", 1000), ("cpu-2", 1000), ("gpu-1", 4000)]);
        let o = owners(&s, &rs);
        let gpu = o.iter().filter(|n| *n == "gpu-1").count() as f64 / rs.len() as f64;
        // 4 of 6 shares.
        assert!((gpu - 4.0 / 6.0).abs() < 0.03, "gpu-1 owns {gpu}");
    }

    #[test]
    fn a_member_warming_up_owns_nothing_yet_and_warms_what_it_will_own() {
        let rs = robots(300);
        let mut joining = Shares::new("e3", 1000);
        joining.join("e1", 1000);
        joining.join("e2", 1000);
        let mut live = joining.clone();
        live.go_live();
        for r in &rs {
            assert_ne!(joining.interest(r), Interest::Own);
            if live.interest(r) == Interest::Own {
                assert_eq!(joining.interest(r), Interest::Warm, "{r}");
            }
        }
        // The two members that see it alive agree with it.
        let mut e1 = pool(&[("e1", 1000), ("e2", 1000)]);
        e1.join("e3", 1000);
        for r in &rs {
            assert_eq!(e1.owner(r) == Some("e3"), live.interest(r) == Interest::Own);
        }
        // A member never removes itself from its own view.
        let mut alone = Shares::new("e1", 1000);
        alone.leave("e1");
        assert_eq!(alone.members().len(), 1);
    }
}
