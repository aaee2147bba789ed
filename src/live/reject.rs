//! Why an input datagram (or a packet off a Vicon stream) was refused as malformed: one set of
//! causes for every input format, counted by cause and named in the daemon's lines.

use super::natnet::NatNetError;
use super::vicon::ViconError;

/// Why a datagram was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reject {
    /// Not this format: the wrong magic or message id (often a wrong port).
    Magic,
    /// Shorter than its header, or its header's own length field.
    Short,
    /// A version this reader does not know.
    Version,
    /// Its length disagrees with what its header says it holds.
    Length,
    /// More markers than the receiver holds.
    TooMany,
    /// Units other than mm (0) or m (1).
    Units,
    /// A coordinate is infinite (NaN is occlusion; infinity is an error).
    NotFinite,
    /// A description whose labels are not NUL-terminated UTF-8, or the wrong count.
    Labels,
    /// A frame whose marker count is not its marker set's label count.
    Count,
    /// It ends inside a field it promises.
    Truncated,
    /// A count larger than the datagram could hold.
    Impossible,
    /// A packet longer than any the format allows.
    TooLong,
    /// A stream description with a frame period of zero.
    Period,
}

impl Reject {
    /// Every cause, in counter order.
    pub const ALL: [Reject; 13] = [
        Reject::Magic,
        Reject::Short,
        Reject::Version,
        Reject::Length,
        Reject::TooMany,
        Reject::Units,
        Reject::NotFinite,
        Reject::Labels,
        Reject::Count,
        Reject::Truncated,
        Reject::Impossible,
        Reject::TooLong,
        Reject::Period,
    ];

    /// A short name for counters and logs.
    pub fn name(self) -> &'static str {
        match self {
            Reject::Magic => "magic",
            Reject::Short => "short",
            Reject::Version => "version",
            Reject::Length => "length",
            Reject::TooMany => "too_many",
            Reject::Units => "units",
            Reject::NotFinite => "not_finite",
            Reject::Labels => "labels",
            Reject::Count => "marker_count",
            Reject::Truncated => "truncated",
            Reject::Impossible => "impossible_count",
            Reject::TooLong => "too_long",
            Reject::Period => "zero_period",
        }
    }
}

impl From<&NatNetError> for Reject {
    fn from(e: &NatNetError) -> Self {
        match e {
            NatNetError::Truncated(_) => Reject::Truncated,
            NatNetError::WrongMessage(_) => Reject::Magic,
            NatNetError::Count(..) => Reject::Impossible,
            NatNetError::Length => Reject::Length,
        }
    }
}

impl From<&ViconError> for Reject {
    fn from(e: &ViconError) -> Self {
        match e {
            ViconError::Magic(_) => Reject::Magic,
            ViconError::TooLong(_) => Reject::TooLong,
            ViconError::Truncated(_) => Reject::Truncated,
            ViconError::ZeroPeriod => Reject::Period,
        }
    }
}

/// Names each condition once: the first time a key comes, its line is logged; later times
/// only count (the caller counts). Holds at most 64 keys, so a flood of new names (from a
/// control sender, say) cannot grow it without bound; past that it stays quiet.
#[derive(Debug)]
pub(crate) struct Once<K>(Vec<K>);

impl<K: PartialEq> Once<K> {
    pub(crate) fn new() -> Self {
        Once(Vec::new())
    }

    /// Logs `msg()` as a warning the first time `key` comes; returns whether this was it.
    pub(crate) fn say(&mut self, key: K, msg: impl FnOnce() -> String) -> bool {
        if self.0.contains(&key) || self.0.len() >= 64 {
            return false;
        }
        self.0.push(key);
        tracing::warn!("{} (said once)", msg());
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_cause_has_its_own_name_and_counter_slot() {
        for (k, r) in Reject::ALL.iter().enumerate() {
            assert_eq!(*r as usize, k, "{r:?} is out of counter order");
        }
        let mut names: Vec<&str> = Reject::ALL.iter().map(|r| r.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), Reject::ALL.len());
        assert_eq!(
            Reject::from(&NatNetError::Truncated("x")),
            Reject::Truncated
        );
        assert_eq!(Reject::from(&ViconError::ZeroPeriod), Reject::Period);
    }

    #[test]
    fn once_says_each_key_once_and_at_most_64_keys() {
        let mut o = Once::new();
        let said: Vec<bool> = [1, 1, 2, 1, 2, 3]
            .iter()
            .map(|&k| o.say(k, String::new))
            .collect();
        assert_eq!(said, [true, false, true, false, false, true]);
        for k in 4..100 {
            o.say(k, String::new);
        }
        assert!(!o.say(1000, String::new), "past 64 keys it stays quiet");
        assert!(!o.say(2, String::new));
    }
}
