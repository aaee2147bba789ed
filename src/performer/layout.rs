//! Marker layouts: the performer's face captured with markers other than its own 102, so that
//! what works for one face's markers is tested on faces whose markers differ (SPEC section 12).
//!
//! - `default`: the performer's own 102 markers;
//! - `animface`: the 41 markers of the real facial capture in `../shared/data/facial` (its
//!   labels, placed where they name: forehead, brows, eyelids, nose, cheeks, mouth, chin);
//! - `head32`: 32 markers with labels of another convention (`L_BROW_IN`, `LIP_UP_L`, ...),
//!   upper forehead and nasion as the rigid ones.

use super::face::{tag, Face, Place, Region as R};

/// The layouts `expressd corpus --layout` knows.
pub const LAYOUTS: [&str; 3] = ["default", "animface", "head32"];

/// The face with a layout's markers; `None` for an unknown name.
pub fn face(name: &str) -> Option<Face> {
    match name {
        "default" => Some(Face::new()),
        "animface" => Some(Face::with_markers(name, &animface())),
        "head32" => Some(Face::with_markers(name, &head32())),
        _ => None,
    }
}

fn skin(x: f32, y: f32, lift: f32, r: R) -> Place {
    Place::Skin(x, y, lift, r, 0)
}

fn animface() -> Vec<(&'static str, Place)> {
    // x to the actor's left: "L" markers at +x.
    vec![
        ("ForeHead_M", skin(0.0, 62.0, 0.0, R::Forehead)),
        ("ForeHead_L", skin(30.0, 60.0, 0.0, R::Forehead)),
        ("ForeHead_R", skin(-30.0, 60.0, 0.0, R::Forehead)),
        ("Leyebrow_M", skin(32.0, 22.0, 1.0, R::Brow)),
        ("Leyebrow_Inside", skin(14.0, 19.0, 1.0, R::Brow)),
        ("Leyebrow_Outside", skin(50.0, 18.0, 1.0, R::Brow)),
        ("Eyebrow_Center", skin(0.0, 16.0, 1.0, R::Brow)),
        ("Reyebrow_M", skin(-32.0, 22.0, 1.0, R::Brow)),
        ("Reyebrow_Inside", skin(-14.0, 19.0, 1.0, R::Brow)),
        ("Reyebrow_Outside", skin(-50.0, 18.0, 1.0, R::Brow)),
        ("NoseTop", Place::Skin(0.0, 5.0, 2.0, R::Skull, tag::BRIDGE)),
        ("NoseHead", skin(0.0, -42.0, 28.0, R::Nose)),
        (
            "NoseHead_L",
            Place::Skin(16.0, -44.0, 8.0, R::Nose, tag::SNEER),
        ),
        (
            "NoseHead_R",
            Place::Skin(-16.0, -44.0, 8.0, R::Nose, tag::SNEER),
        ),
        ("Leye_Up", Place::Lid(1.0, 0.0, 0.55, R::UpperLid)),
        ("Leye_Down", Place::Lid(1.0, 0.0, -0.5, R::LowerLid)),
        ("Leye_Inside", skin(19.0, 0.0, 0.0, R::Cheek)),
        ("Leye_Outside", skin(46.0, 1.0, 0.0, R::Cheek)),
        ("Reye_Up", Place::Lid(-1.0, 0.0, 0.55, R::UpperLid)),
        ("Reye_Down", Place::Lid(-1.0, 0.0, -0.5, R::LowerLid)),
        ("Reye_Inside", skin(-19.0, 0.0, 0.0, R::Cheek)),
        ("Reye_Outside", skin(-46.0, 1.0, 0.0, R::Cheek)),
        ("Lcheek_Up", skin(40.0, -20.0, 0.0, R::Cheek)),
        ("Lcheek_Down", skin(42.0, -50.0, 0.0, R::Cheek)),
        ("Lcheek_Outside", skin(58.0, -34.0, 0.0, R::Cheek)),
        ("Rcheek_up", skin(-40.0, -20.0, 0.0, R::Cheek)),
        ("Rcheek_Down", skin(-42.0, -50.0, 0.0, R::Cheek)),
        ("Rcheek_Outside", skin(-58.0, -34.0, 0.0, R::Cheek)),
        ("Mouth_Up", skin(0.0, -64.0, 6.0, R::UpperLip)),
        ("Mouth_Down", skin(0.0, -80.0, 6.0, R::LowerLip)),
        ("Mouth_UpL1", skin(9.0, -64.6, 5.0, R::UpperLip)),
        ("Mouth_Lend", skin(25.0, -72.0, 0.0, R::Corner)),
        ("Mouth_UpR1", skin(-9.0, -64.6, 5.0, R::UpperLip)),
        ("Mouth_Rend", skin(-25.0, -72.0, 0.0, R::Corner)),
        ("Mouth_DownL", skin(11.0, -79.0, 4.5, R::LowerLip)),
        ("Mouth_DownR", skin(-11.0, -79.0, 4.5, R::LowerLip)),
        ("Chin", skin(0.0, -108.0, 2.0, R::Jaw)),
        ("Chin_R1", skin(-17.0, -105.0, 1.0, R::Jaw)),
        ("Chin_R2", skin(-34.0, -100.0, 0.0, R::Jaw)),
        ("Chin_L1", skin(17.0, -105.0, 1.0, R::Jaw)),
        ("Chin_L2", skin(34.0, -100.0, 0.0, R::Jaw)),
    ]
}

fn head32() -> Vec<(&'static str, Place)> {
    let uf = |x: f32, y: f32| Place::Skin(x, y, 0.0, R::Forehead, tag::UPPER_FOREHEAD);
    vec![
        ("HEAD_L", uf(25.0, 66.0)),
        ("HEAD_C", uf(0.0, 68.0)),
        ("HEAD_R", uf(-25.0, 66.0)),
        ("NASION", Place::Skin(0.0, 5.0, 2.0, R::Skull, tag::BRIDGE)),
        ("L_BROW_IN", skin(12.0, 18.0, 1.0, R::Brow)),
        ("L_BROW_MID", skin(30.0, 22.0, 1.0, R::Brow)),
        ("L_BROW_OUT", skin(50.0, 18.0, 1.0, R::Brow)),
        ("R_BROW_IN", skin(-12.0, 18.0, 1.0, R::Brow)),
        ("R_BROW_MID", skin(-30.0, 22.0, 1.0, R::Brow)),
        ("R_BROW_OUT", skin(-50.0, 18.0, 1.0, R::Brow)),
        ("L_LID_UP", Place::Lid(1.0, 0.0, 0.55, R::UpperLid)),
        ("R_LID_UP", Place::Lid(-1.0, 0.0, 0.55, R::UpperLid)),
        ("NOSE_TIP", skin(0.0, -42.0, 28.0, R::Nose)),
        ("NOSE_L", Place::Skin(16.0, -44.0, 8.0, R::Nose, tag::SNEER)),
        (
            "NOSE_R",
            Place::Skin(-16.0, -44.0, 8.0, R::Nose, tag::SNEER),
        ),
        ("L_CHEEK_HI", skin(40.0, -22.0, 0.0, R::Cheek)),
        ("L_CHEEK_LO", skin(45.0, -50.0, 0.0, R::Cheek)),
        ("L_NLF", Place::Skin(26.0, -60.0, 0.5, R::Cheek, tag::SNEER)),
        ("R_CHEEK_HI", skin(-40.0, -22.0, 0.0, R::Cheek)),
        ("R_CHEEK_LO", skin(-45.0, -50.0, 0.0, R::Cheek)),
        (
            "R_NLF",
            Place::Skin(-26.0, -60.0, 0.5, R::Cheek, tag::SNEER),
        ),
        ("LIP_UP", skin(0.0, -64.0, 6.0, R::UpperLip)),
        ("LIP_UP_L", skin(12.0, -65.0, 4.5, R::UpperLip)),
        ("LIP_UP_R", skin(-12.0, -65.0, 4.5, R::UpperLip)),
        ("LIP_LO", skin(0.0, -80.0, 6.0, R::LowerLip)),
        ("LIP_LO_L", skin(12.0, -79.0, 4.5, R::LowerLip)),
        ("LIP_LO_R", skin(-12.0, -79.0, 4.5, R::LowerLip)),
        ("LIP_L", skin(25.0, -72.0, 0.0, R::Corner)),
        ("LIP_R", skin(-25.0, -72.0, 0.0, R::Corner)),
        ("CHIN", skin(0.0, -108.0, 2.0, R::Jaw)),
        ("JAW_L", skin(42.0, -104.0, 0.0, R::Jaw)),
        ("JAW_R", skin(-42.0, -104.0, 0.0, R::Jaw)),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_layout_has_unique_labels_and_the_animface_labels_are_the_captures() {
        for name in LAYOUTS {
            let f = face(name).unwrap();
            let mut l = f.labels();
            let n = l.len();
            l.sort();
            l.dedup();
            assert_eq!(l.len(), n, "{name}");
            assert!(f.rest().iter().all(|v| v.is_finite()));
        }
        assert_eq!(face("animface").unwrap().markers.len(), 41);
        assert_eq!(face("head32").unwrap().markers.len(), 32);
        assert!(face("nope").is_none());
    }
}
