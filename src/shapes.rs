//! Blend-shape names: Apple ARKit's 52, in Apple's order, which every stage speaks.

/// Number of ARKit blend shapes.
pub const COUNT: usize = 52;

/// ARKit's blend shapes in Apple's documented order (ARFaceAnchor.BlendShapeLocation).
pub const ARKIT: [&str; COUNT] = [
    "eyeBlinkLeft",
    "eyeLookDownLeft",
    "eyeLookInLeft",
    "eyeLookOutLeft",
    "eyeLookUpLeft",
    "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight",
    "eyeLookDownRight",
    "eyeLookInRight",
    "eyeLookOutRight",
    "eyeLookUpRight",
    "eyeSquintRight",
    "eyeWideRight",
    "jawForward",
    "jawLeft",
    "jawRight",
    "jawOpen",
    "mouthClose",
    "mouthFunnel",
    "mouthPucker",
    "mouthLeft",
    "mouthRight",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
];

/// Index of an ARKit shape by name.
pub fn index(name: &str) -> Option<usize> {
    ARKIT.iter().position(|n| *n == name)
}

/// Named indices, so code reads `S::JAW_OPEN` rather than `17`.
#[allow(missing_docs)]
pub mod idx {
    pub const EYE_BLINK_L: usize = 0;
    pub const EYE_LOOK_DOWN_L: usize = 1;
    pub const EYE_LOOK_UP_L: usize = 4;
    pub const EYE_SQUINT_L: usize = 5;
    pub const EYE_WIDE_L: usize = 6;
    pub const EYE_BLINK_R: usize = 7;
    pub const EYE_LOOK_DOWN_R: usize = 8;
    pub const EYE_LOOK_UP_R: usize = 11;
    pub const EYE_SQUINT_R: usize = 12;
    pub const EYE_WIDE_R: usize = 13;
    pub const JAW_FORWARD: usize = 14;
    pub const JAW_LEFT: usize = 15;
    pub const JAW_RIGHT: usize = 16;
    pub const JAW_OPEN: usize = 17;
    pub const MOUTH_CLOSE: usize = 18;
    pub const MOUTH_FUNNEL: usize = 19;
    pub const MOUTH_PUCKER: usize = 20;
    pub const MOUTH_LEFT: usize = 21;
    pub const MOUTH_RIGHT: usize = 22;
    pub const MOUTH_SMILE_L: usize = 23;
    pub const MOUTH_SMILE_R: usize = 24;
    pub const MOUTH_FROWN_L: usize = 25;
    pub const MOUTH_FROWN_R: usize = 26;
    pub const MOUTH_DIMPLE_L: usize = 27;
    pub const MOUTH_DIMPLE_R: usize = 28;
    pub const MOUTH_STRETCH_L: usize = 29;
    pub const MOUTH_STRETCH_R: usize = 30;
    pub const MOUTH_ROLL_LOWER: usize = 31;
    pub const MOUTH_ROLL_UPPER: usize = 32;
    pub const MOUTH_SHRUG_LOWER: usize = 33;
    pub const MOUTH_SHRUG_UPPER: usize = 34;
    pub const MOUTH_PRESS_L: usize = 35;
    pub const MOUTH_PRESS_R: usize = 36;
    pub const MOUTH_LOWER_DOWN_L: usize = 37;
    pub const MOUTH_LOWER_DOWN_R: usize = 38;
    pub const MOUTH_UPPER_UP_L: usize = 39;
    pub const MOUTH_UPPER_UP_R: usize = 40;
    pub const BROW_DOWN_L: usize = 41;
    pub const BROW_DOWN_R: usize = 42;
    pub const BROW_INNER_UP: usize = 43;
    pub const BROW_OUTER_UP_L: usize = 44;
    pub const BROW_OUTER_UP_R: usize = 45;
    pub const CHEEK_PUFF: usize = 46;
    pub const CHEEK_SQUINT_L: usize = 47;
    pub const CHEEK_SQUINT_R: usize = 48;
    pub const NOSE_SNEER_L: usize = 49;
    pub const NOSE_SNEER_R: usize = 50;
    pub const TONGUE_OUT: usize = 51;
}

#[cfg(test)]
mod tests {
    #[test]
    fn indices_match_names() {
        use super::idx::*;
        for (i, n) in [
            (JAW_OPEN, "jawOpen"),
            (MOUTH_SMILE_R, "mouthSmileRight"),
            (BROW_INNER_UP, "browInnerUp"),
            (TONGUE_OUT, "tongueOut"),
            (EYE_WIDE_R, "eyeWideRight"),
            (MOUTH_UPPER_UP_R, "mouthUpperUpRight"),
            (NOSE_SNEER_L, "noseSneerLeft"),
        ] {
            assert_eq!(super::ARKIT[i], n);
        }
    }
}
