//! Speech: an ARPAbet phone set, a lexicon, phoneme-balanced sentences, visemes, phone
//! durations, and coarticulation by Cohen-Massaro dominance functions.
//!
//! Coarticulation (Cohen and Massaro 1993): each phone has, per articulator group, a target and a
//! dominance `D(t) = a * exp(-theta * |t - centre|)`; a control's value is the dominance-weighted
//! mean of the targets of nearby phones. Phones with weak lip dominance (K, G, HH, T, D) take
//! their lip shape from their neighbours, so the same phone looks different in "UW K UW" and
//! "IY K IY".

use crate::shapes::{idx as S, COUNT};

/// Silence label (written as an empty interval, as Montreal Forced Aligner does).
pub const SIL: &str = "";

/// The ARPAbet phones without stress, plus the silence label.
pub const PHONES: [&str; 39] = [
    "AA", "AE", "AH", "AO", "AW", "AY", "B", "CH", "D", "DH", "EH", "ER", "EY", "F", "G", "HH",
    "IH", "IY", "JH", "K", "L", "M", "N", "NG", "OW", "OY", "P", "R", "S", "SH", "T", "TH", "UH",
    "UW", "V", "W", "Y", "Z", "ZH",
];

/// A word and its pronunciation (ARPAbet with stress digits on vowels).
pub struct Entry {
    /// Spelling.
    pub word: &'static str,
    /// Pronunciation.
    pub phones: &'static str,
}

macro_rules! lexicon {
    ($($w:literal => $p:literal),* $(,)?) => { &[$(Entry { word: $w, phones: $p }),*] };
}

/// The performer's lexicon (CMU Pronouncing Dictionary conventions).
pub const LEXICON: &[Entry] = lexicon! {
    "the" => "DH AH0", "birch" => "B ER1 CH", "canoe" => "K AH0 N UW1", "slid" => "S L IH1 D", "on" => "AA1 N",
    "smooth" => "S M UW1 DH", "planks" => "P L AE1 NG K S", "glue" => "G L UW1", "sheet" => "SH IY1 T",
    "to" => "T UW1", "dark" => "D AA1 R K", "blue" => "B L UW1", "background" => "B AE1 K G R AW2 N D",
    "it" => "IH1 T", "is" => "IH1 Z", "easy" => "IY1 Z IY0", "tell" => "T EH1 L", "depth" => "D EH1 P TH",
    "of" => "AH1 V", "a" => "AH0", "well" => "W EH1 L", "these" => "DH IY1 Z", "days" => "D EY1 Z",
    "chicken" => "CH IH1 K AH0 N", "leg" => "L EH1 G", "rare" => "R EH1 R", "dish" => "D IH1 SH",
    "rice" => "R AY1 S", "often" => "AO1 F AH0 N", "served" => "S ER1 V D", "in" => "IH1 N",
    "round" => "R AW1 N D", "bowls" => "B OW1 L Z", "juice" => "JH UW1 S", "lemons" => "L EH1 M AH0 N Z",
    "makes" => "M EY1 K S", "fine" => "F AY1 N", "punch" => "P AH1 N CH", "box" => "B AA1 K S",
    "was" => "W AA1 Z", "thrown" => "TH R OW1 N", "beside" => "B IH0 S AY1 D", "parked" => "P AA1 R K T",
    "truck" => "T R AH1 K", "hogs" => "HH AA1 G Z", "were" => "W ER1", "fed" => "F EH1 D",
    "chopped" => "CH AA1 P T", "corn" => "K AO1 R N", "and" => "AH0 N D", "garbage" => "G AA1 R B IH0 JH",
    "four" => "F AO1 R", "hours" => "AW1 ER0 Z", "steady" => "S T EH1 D IY0", "work" => "W ER1 K",
    "faced" => "F EY1 S T", "us" => "AH1 S", "large" => "L AA1 R JH", "size" => "S AY1 Z",
    "stockings" => "S T AA1 K IH0 NG Z", "hard" => "HH AA1 R D", "sell" => "S EH1 L", "boy" => "B OY1",
    "there" => "DH EH1 R", "when" => "W EH1 N", "sun" => "S AH1 N", "rose" => "R OW1 Z", "rod" => "R AA1 D",
    "used" => "Y UW1 Z D", "catch" => "K AE1 CH", "pink" => "P IH1 NG K", "salmon" => "S AE1 M AH0 N",
    "source" => "S AO1 R S", "huge" => "HH Y UW1 JH", "river" => "R IH1 V ER0", "clear" => "K L IH1 R",
    "spring" => "S P R IH1 NG", "kick" => "K IH1 K", "ball" => "B AO1 L", "straight" => "S T R EY1 T",
    "follow" => "F AA1 L OW0", "through" => "TH R UW1", "help" => "HH EH1 L P", "woman" => "W UH1 M AH0 N",
    "get" => "G EH1 T", "back" => "B AE1 K", "her" => "HH ER1", "feet" => "F IY1 T", "pot" => "P AA1 T",
    "tea" => "T IY1", "helps" => "HH EH1 L P S", "pass" => "P AE1 S", "evening" => "IY1 V N IH0 NG",
    "smoky" => "S M OW1 K IY0", "fires" => "F AY1 ER0 Z", "lack" => "L AE1 K", "flame" => "F L EY1 M",
    "heat" => "HH IY1 T", "soft" => "S AO1 F T", "cushion" => "K UH1 SH AH0 N", "broke" => "B R OW1 K",
    "man's" => "M AE1 N Z", "fall" => "F AO1 L", "salt" => "S AO1 L T", "breeze" => "B R IY1 Z",
    "came" => "K EY1 M", "across" => "AH0 K R AO1 S", "from" => "F R AH1 M", "sea" => "S IY1",
    "girl" => "G ER1 L", "at" => "AE1 T", "booth" => "B UW1 TH", "sold" => "S OW1 L D",
    "fifty" => "F IH1 F T IY0", "bonds" => "B AA1 N D Z", "small" => "S M AO1 L", "pup" => "P AH1 P",
    "gnawed" => "N AO1 D", "hole" => "HH OW1 L", "sock" => "S AA1 K", "fish" => "F IH1 SH",
    "twisted" => "T W IH1 S T IH0 D", "turned" => "T ER1 N D", "bent" => "B EH1 N T", "hook" => "HH UH1 K",
    "press" => "P R EH1 S", "pants" => "P AE1 N T S", "sew" => "S OW1", "button" => "B AH1 T AH0 N",
    "vest" => "V EH1 S T", "swan" => "S W AA1 N", "dive" => "D AY1 V", "far" => "F AA1 R",
    "short" => "SH AO1 R T", "perfect" => "P ER1 F IH0 K T", "beauty" => "B Y UW1 T IY0", "view" => "V Y UW1",
    "stunned" => "S T AH1 N D", "young" => "Y AH1 NG", "two" => "T UW1", "swam" => "S W AE1 M",
    "tank" => "T AE1 NG K", "purse" => "P ER1 S", "full" => "F UH1 L", "useless" => "Y UW1 S L AH0 S",
    "trash" => "T R AE1 SH", "colt" => "K OW1 L T", "reared" => "R IH1 R D", "threw" => "TH R UW1",
    "tall" => "T AO1 L", "rider" => "R AY1 D ER0", "snowed" => "S N OW1 D", "rained" => "R EY1 N D",
    "hailed" => "HH EY1 L D", "same" => "S EY1 M", "morning" => "M AO1 R N IH0 NG", "read" => "R IY1 D",
    "verse" => "V ER1 S", "out" => "AW1 T", "loud" => "L AW1 D", "for" => "F AO1 R",
    "pleasure" => "P L EH1 ZH ER0",
};

/// Phoneme-balanced sentences (Harvard sentences, lists 1 to 3; IEEE 1969). Together they hold
/// every ARPAbet phone.
pub const SENTENCES: [&str; 30] = [
    "the birch canoe slid on the smooth planks",
    "glue the sheet to the dark blue background",
    "it is easy to tell the depth of a well",
    "these days a chicken leg is a rare dish",
    "rice is often served in round bowls",
    "the juice of lemons makes fine punch",
    "the box was thrown beside the parked truck",
    "the hogs were fed chopped corn and garbage",
    "four hours of steady work faced us",
    "a large size in stockings is hard to sell",
    "the boy was there when the sun rose",
    "a rod is used to catch pink salmon",
    "the source of the huge river is the clear spring",
    "kick the ball straight and follow through",
    "help the woman get back to her feet",
    "a pot of tea helps to pass the evening",
    "smoky fires lack flame and heat",
    "the soft cushion broke the man's fall",
    "the salt breeze came across from the sea",
    "the girl at the booth sold fifty bonds",
    "the small pup gnawed a hole in the sock",
    "the fish twisted and turned on the bent hook",
    "press the pants and sew a button on the vest",
    "the swan dive was far short of perfect",
    "the beauty of the view stunned the young boy",
    "two blue fish swam in the tank",
    "her purse was full of useless trash",
    "the colt reared and threw the tall rider",
    "it snowed rained and hailed the same morning",
    "read verse out loud for pleasure",
];

/// A word's pronunciation, if the lexicon has it.
pub fn pronounce(word: &str) -> Option<Vec<&'static str>> {
    LEXICON
        .iter()
        .find(|e| e.word == word)
        .map(|e| e.phones.split_whitespace().collect())
}

/// Base phone without its stress digit.
pub fn base(phone: &str) -> &str {
    phone.trim_end_matches(|c: char| c.is_ascii_digit())
}

/// Whether a label is silence or a short pause (as aligners write them).
pub fn is_silence(label: &str) -> bool {
    matches!(
        label.trim(),
        "" | "sil" | "sp" | "spn" | "pau" | "SIL" | "SP" | "<sil>"
    )
}

/// Whether a phone is a vowel, and its stress (0, 1, 2).
pub fn vowel_stress(phone: &str) -> Option<u8> {
    let d = phone.chars().last()?.to_digit(10)?;
    Some(d as u8)
}

/// Articulator groups with their own dominance.
#[derive(Clone, Copy)]
enum Group {
    Jaw = 0,
    Lips = 1,
}

/// A viseme: control targets and dominance per group.
#[derive(Clone, Copy, Debug)]
pub struct Viseme {
    /// Targets for the speech controls (see [`SPEECH_CONTROLS`]).
    pub target: [f32; NSPEECH],
    /// Dominance magnitude per group (jaw, lips).
    pub alpha: [f32; 2],
    /// Dominance decay per group, 1/s.
    pub theta: [f32; 2],
}

/// Controls that speech drives.
pub const SPEECH_CONTROLS: [usize; NSPEECH] = [
    S::JAW_OPEN,
    S::MOUTH_CLOSE,
    S::MOUTH_FUNNEL,
    S::MOUTH_PUCKER,
    S::MOUTH_STRETCH_L,
    S::MOUTH_STRETCH_R,
    S::MOUTH_UPPER_UP_L,
    S::MOUTH_UPPER_UP_R,
    S::MOUTH_LOWER_DOWN_L,
    S::MOUTH_LOWER_DOWN_R,
    S::MOUTH_ROLL_LOWER,
    S::MOUTH_PRESS_L,
    S::MOUTH_PRESS_R,
    S::TONGUE_OUT,
];
/// Number of speech controls.
pub const NSPEECH: usize = 14;
const GROUP_OF: [Group; NSPEECH] = [
    Group::Jaw,
    Group::Lips,
    Group::Lips,
    Group::Lips,
    Group::Lips,
    Group::Lips,
    Group::Lips,
    Group::Lips,
    Group::Jaw,
    Group::Jaw,
    Group::Lips,
    Group::Lips,
    Group::Lips,
    Group::Jaw,
];

#[allow(clippy::too_many_arguments)]
fn vis(
    jaw: f32,
    close: f32,
    funnel: f32,
    pucker: f32,
    stretch: f32,
    up: f32,
    down: f32,
    roll: f32,
    press: f32,
    tongue: f32,
    alpha: [f32; 2],
    theta: [f32; 2],
) -> Viseme {
    Viseme {
        target: [
            jaw, close, funnel, pucker, stretch, stretch, up, up, down, down, roll, press, press,
            tongue,
        ],
        alpha,
        theta,
    }
}

/// The viseme of a phone (stress digits allowed).
pub fn viseme(phone: &str) -> Viseme {
    let strong = [1.0, 1.0];
    let vowel = [1.0, 0.7];
    let fast = [40.0, 45.0];
    let mid = [28.0, 30.0];
    let weak_lips = [0.7, 0.06];
    let v = match base(phone) {
        "AA" => vis(
            0.40, 0.0, 0.05, 0.0, 0.05, 0.1, 0.25, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "AE" => vis(
            0.36, 0.0, 0.0, 0.0, 0.30, 0.2, 0.2, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "AH" => vis(
            0.30, 0.0, 0.05, 0.0, 0.05, 0.05, 0.15, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "AO" => vis(
            0.36, 0.0, 0.35, 0.15, 0.0, 0.05, 0.15, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "AW" => vis(
            0.34, 0.0, 0.25, 0.3, 0.0, 0.05, 0.15, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "AY" => vis(
            0.36, 0.0, 0.0, 0.0, 0.2, 0.1, 0.2, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "EH" => vis(
            0.28, 0.0, 0.0, 0.0, 0.22, 0.1, 0.15, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "ER" => vis(
            0.18, 0.0, 0.35, 0.25, 0.0, 0.05, 0.05, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "EY" => vis(
            0.22, 0.0, 0.0, 0.0, 0.32, 0.1, 0.1, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "IH" => vis(
            0.18, 0.0, 0.0, 0.0, 0.28, 0.05, 0.05, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "IY" => vis(
            0.12, 0.0, 0.0, 0.0, 0.45, 0.05, 0.0, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "OW" => vis(
            0.26, 0.0, 0.3, 0.5, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "OY" => vis(
            0.26, 0.0, 0.2, 0.4, 0.1, 0.0, 0.1, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "UH" => vis(
            0.18, 0.0, 0.2, 0.4, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "UW" => vis(
            0.12, 0.0, 0.2, 0.75, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, vowel, mid,
        ),
        "P" | "B" | "M" => vis(
            0.06, 0.7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.35, 0.0, strong, fast,
        ),
        "F" | "V" => vis(
            0.08, 0.0, 0.0, 0.0, 0.0, 0.15, 0.0, 0.55, 0.0, 0.0, strong, fast,
        ),
        "TH" | "DH" => vis(
            0.12,
            0.0,
            0.0,
            0.0,
            0.05,
            0.0,
            0.05,
            0.0,
            0.0,
            0.35,
            [0.8, 0.3],
            mid,
        ),
        "SH" | "ZH" | "CH" | "JH" => vis(
            0.10,
            0.0,
            0.5,
            0.25,
            0.0,
            0.1,
            0.05,
            0.0,
            0.0,
            0.0,
            [0.8, 0.8],
            mid,
        ),
        "R" => vis(
            0.10,
            0.0,
            0.2,
            0.3,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            [0.6, 0.5],
            mid,
        ),
        "W" => vis(
            0.05,
            0.0,
            0.15,
            0.8,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            [0.6, 1.0],
            fast,
        ),
        "Y" => vis(
            0.08,
            0.0,
            0.0,
            0.0,
            0.2,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            [0.6, 0.4],
            mid,
        ),
        "S" | "Z" => vis(
            0.06,
            0.0,
            0.0,
            0.0,
            0.12,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            [0.8, 0.15],
            mid,
        ),
        "T" | "D" | "N" | "L" => vis(
            0.10, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0, weak_lips, mid,
        ),
        "K" | "G" | "NG" | "HH" => vis(
            0.14,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            [0.4, 0.04],
            mid,
        ),
        _ => vis(
            0.02,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            [0.3, 0.3],
            [12.0, 12.0],
        ),
    };
    match vowel_stress(phone) {
        Some(1) => scale_jaw(v, 1.12),
        Some(0) => scale_jaw(v, 0.75),
        _ => v,
    }
}

fn scale_jaw(mut v: Viseme, k: f32) -> Viseme {
    v.target[0] *= k;
    v
}

/// One timed phone.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedPhone {
    /// Label (ARPAbet with stress, or [`SIL`]).
    pub label: String,
    /// Start, seconds.
    pub start: f64,
    /// End, seconds.
    pub end: f64,
    /// Index of the word it belongs to (`None` for silences).
    pub word: Option<usize>,
}

/// How an emotion changes articulation: tempo, pauses, lengthening, jaw, rounding.
#[derive(Debug, Clone, Copy)]
pub struct Articulation {
    /// Duration multiplier (sad > 1, angry < 1).
    pub tempo: f64,
    /// Extra lengthening of stressed vowels.
    pub stressed_lengthening: f64,
    /// Probability of a pause between two words.
    pub pause_prob: f64,
    /// Mean pause length, s.
    pub pause_s: f64,
    /// Jaw opening multiplier.
    pub jaw: f32,
    /// How far targets go from rest (sad speech is slurred).
    pub precision: f32,
}

/// Base duration of a phone, seconds (before tempo and jitter).
pub fn base_duration(phone: &str) -> f64 {
    match (vowel_stress(phone), base(phone)) {
        (Some(_), "AW" | "AY" | "OY" | "EY" | "OW") => 0.115,
        (Some(_), _) => 0.085,
        (None, "P" | "B" | "T" | "D" | "K" | "G") => 0.065,
        (None, "CH" | "JH" | "SH" | "ZH" | "S" | "Z" | "F" | "V" | "TH") => 0.085,
        (None, "HH") => 0.055,
        (None, _) => 0.06,
    }
}

/// Speech controls at time `t` (dominance-weighted targets over nearby phones); writes the
/// values into `w` at [`SPEECH_CONTROLS`]. `phones` must be sorted by time; `hint` is the index
/// of a phone near `t` and is updated.
pub fn controls_at(
    phones: &[TimedPhone],
    visemes: &[Viseme],
    art: &Articulation,
    t: f64,
    hint: &mut usize,
    w: &mut [f32; COUNT],
) {
    if phones.is_empty() {
        return;
    }
    let mut i = (*hint).min(phones.len() - 1);
    while i + 1 < phones.len() && phones[i].end <= t {
        i += 1;
    }
    while i > 0 && phones[i].start > t {
        i -= 1;
    }
    *hint = i;
    let lo = i.saturating_sub(6);
    let hi = (i + 7).min(phones.len());
    let mut num = [0f32; NSPEECH];
    let mut den = [0f32; 2];
    for k in lo..hi {
        let p = &phones[k];
        let v = &visemes[k];
        let centre = 0.5 * (p.start + p.end);
        let half = 0.5 * (p.end - p.start);
        // Inside the phone its dominance is flat at the peak; it decays from the edges outward.
        let d = ((t - centre).abs() - half).max(0.0) as f32;
        let dom = [
            v.alpha[0] * (-v.theta[0] * d).exp(),
            v.alpha[1] * (-v.theta[1] * d).exp(),
        ];
        for c in 0..NSPEECH {
            num[c] += dom[GROUP_OF[c] as usize] * v.target[c];
        }
        den[0] += dom[0];
        den[1] += dom[1];
    }
    for c in 0..NSPEECH {
        let g = GROUP_OF[c] as usize;
        let mut v = if den[g] > 0.0 { num[c] / den[g] } else { 0.0 };
        v *= art.precision;
        if c == 0 {
            v *= art.jaw;
        }
        w[SPEECH_CONTROLS[c]] = v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lexicon_covers_the_sentences_and_every_phone() {
        let mut seen = std::collections::BTreeSet::new();
        for s in SENTENCES {
            for w in s.split_whitespace() {
                let p = pronounce(w).unwrap_or_else(|| panic!("{w} missing"));
                for ph in p {
                    assert!(PHONES.contains(&base(ph)), "{ph}");
                    seen.insert(base(ph).to_string());
                }
            }
        }
        assert_eq!(seen.len(), PHONES.len());
    }
}
