//! The performer's face: 102 markers on plausible geometry (mm), deformed *nonlinearly* by the
//! 52 ARKit controls.
//!
//! Head frame: x to the actor's left, y up, z forward (out of the face); the origin lies between
//! the ears at the level of the jaw hinge region. Nonlinear on purpose, so that inverse problems
//! (blend-shape solving, PCA) are not solved by construction:
//! - the jaw *rotates* about a hinge near the ear (and slides forward, swings sideways);
//! - lips that meet *collide*: they cannot pass through each other, they compress and bulge;
//! - smiling pulls the corners along a curved path and the cheeks bulge with the square of it;
//! - skin *slides* over the skull: markers moved in x/y follow the face surface in z;
//! - eyelids rotate over the eyeball.

use crate::shapes::{idx as S, COUNT};

/// Number of markers on the face.
pub const MARKERS: usize = 102;

/// Jaw hinge (temporomandibular joint, mid-line), head frame, mm.
const HINGE: [f32; 3] = [0.0, -25.0, 0.0];
/// Jaw rotation at jawOpen = 1, radians (about 42 mm at the chin: a wide-open mouth).
const JAW_MAX_RAD: f32 = 0.35;
/// Eyeball radius, mm.
const EYE_R: f32 = 13.0;

/// What a marker is attached to; decides which controls move it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Region {
    /// Forehead skin.
    Forehead,
    /// Rigid skull (temples, tragus, nose bridge): the stable markers.
    Skull,
    /// Eyebrows.
    Brow,
    /// Upper eyelid (ignored by analysis, as in the paper).
    UpperLid,
    /// Lower eyelid (ignored by analysis).
    LowerLid,
    /// Nose.
    Nose,
    /// Cheeks and nasolabial folds.
    Cheek,
    /// Outer upper lip and philtrum.
    UpperLip,
    /// Outer lower lip.
    LowerLip,
    /// Inner upper lip (vermilion edge).
    UpperLipInner,
    /// Inner lower lip.
    LowerLipInner,
    /// Lip corners.
    Corner,
    /// Chin, mentolabial sulcus, jaw line.
    Jaw,
}

/// One marker: label, rest position, region.
#[derive(Debug, Clone)]
pub struct Marker {
    /// Label (as written to C3D).
    pub label: String,
    /// Rest position in the head frame, mm.
    pub rest: [f32; 3],
    /// Region.
    pub region: Region,
    /// Fraction of jaw motion the marker follows.
    jaw: f32,
    /// Eye centre (for lid markers) and angle of the lid point on the eyeball.
    lid: Option<([f32; 3], f32, f32)>,
    /// Surface offset (how far above the skull surface the marker sits).
    lift: f32,
    /// What else moves it ([`tag`] bits: raised by a sneer, the near-rigid upper forehead,
    /// the nose bridge).
    tags: u8,
}

/// [`Marker`] tags.
pub mod tag {
    /// Nasolabial fold, nose wing or base: rises with a sneer and the upper lip.
    pub const SNEER: u8 = 1;
    /// Upper forehead: nearly, not perfectly, rigid.
    pub const UPPER_FOREHEAD: u8 = 2;
    /// Nose bridge: dips a little with the brows.
    pub const BRIDGE: u8 = 4;
}

/// Height of the skull/skin surface in z at (x, y), before marker offsets.
fn surface(x: f32, y: f32) -> f32 {
    // Profile along the mid-line, then wrapping back with x^2.
    const PROFILE: [(f32, f32); 9] = [
        (-125.0, 70.0),
        (-110.0, 86.0),
        (-90.0, 92.0),
        (-72.0, 98.0),
        (-45.0, 94.0),
        (-20.0, 92.0),
        (15.0, 95.0),
        (40.0, 90.0),
        (75.0, 74.0),
    ];
    let z0 = if y <= PROFILE[0].0 {
        PROFILE[0].1
    } else if y >= PROFILE[PROFILE.len() - 1].0 {
        PROFILE[PROFILE.len() - 1].1
    } else {
        let k = PROFILE
            .windows(2)
            .position(|w| y >= w[0].0 && y <= w[1].0)
            .unwrap_or(0);
        let (a, b) = (PROFILE[k], PROFILE[k + 1]);
        let u = (y - a.0) / (b.0 - a.0);
        // Smoothstep between profile points keeps the surface's slope continuous enough.
        let u = u * u * (3.0 - 2.0 * u);
        a.1 + (b.1 - a.1) * u
    };
    z0 - 0.0105 * x * x
}

fn gauss(d: f32, s: f32) -> f32 {
    (-(d / s) * (d / s)).exp()
}

/// The face: markers and their deformation.
#[derive(Debug, Clone)]
pub struct Face {
    /// Markers in storage order.
    pub markers: Vec<Marker>,
    /// (upper inner, lower inner, upper outer, lower outer) lip markers that collide.
    pairs: Vec<(usize, usize, usize, usize)>,
    /// The layout's name.
    pub layout: String,
}

/// Where one marker of a layout sits on the performer's face.
#[derive(Debug, Clone, Copy)]
pub enum Place {
    /// On the skin at (x, y), `lift` mm above the surface, moving as `region` does, with
    /// [`tag`] bits.
    Skin(f32, f32, f32, Region, u8),
    /// On an eyelid: the eye's side (+1 left, -1 right), the offset across the eye, the lid
    /// angle (upper lids above the equator, lower below).
    Lid(f32, f32, f32, Region),
}

/// The jaw share of a skin marker of `region` at height `y`.
fn jaw_share(region: Region, y: f32) -> f32 {
    match region {
        Region::LowerLip | Region::LowerLipInner | Region::Jaw => 1.0,
        Region::Corner => 0.45,
        Region::Cheek if y < -55.0 => 0.45,
        Region::Cheek if y < -38.0 => 0.2,
        _ => 0.0,
    }
}

impl Marker {
    fn place(label: &str, p: Place) -> Marker {
        match p {
            Place::Skin(x, y, lift, region, tags) => Marker {
                label: label.to_string(),
                rest: [x, y, surface(x, y) + lift],
                region,
                jaw: jaw_share(region, y),
                lid: None,
                lift,
                tags,
            },
            Place::Lid(side, dx, angle, region) => lid_marker(
                label.to_string(),
                [32.0 * side, 0.0, 72.0],
                dx * side,
                angle,
                region,
            ),
        }
    }
}

impl Default for Face {
    fn default() -> Self {
        Face::new()
    }
}

impl Face {
    /// The performer's face.
    pub fn new() -> Self {
        let mut m: Vec<Marker> = Vec::with_capacity(MARKERS);
        let mut add = |label: String, x: f32, y: f32, lift: f32, region: Region| {
            let jaw = jaw_share(region, y);
            let tags = if label.starts_with("NLF")
                || label.starts_with("NOSE_ALA")
                || label == "NOSE_BASE"
            {
                tag::SNEER
            } else if label.starts_with("FH_U") {
                tag::UPPER_FOREHEAD
            } else if label == "NOSE_BRIDGE" {
                tag::BRIDGE
            } else {
                0
            };
            let rest = [x, y, surface(x, y) + lift];
            m.push(Marker {
                label,
                rest,
                region,
                jaw,
                lid: None,
                lift,
                tags,
            });
        };
        // Forehead 3 x 3.
        for (row, y) in [("U", 66.0), ("M", 50.0), ("L", 35.0)] {
            for (col, x) in [("R", -30.0), ("C", 0.0), ("L", 30.0)] {
                add(format!("FH_{row}{col}"), x, y, 0.0, Region::Forehead);
            }
        }
        for (s, sx) in [("L", 1.0f32), ("R", -1.0)] {
            add(
                format!("TEMPLE_{s}_UP"),
                62.0 * sx,
                30.0,
                0.0,
                Region::Skull,
            );
            add(format!("TEMPLE_{s}_LO"), 64.0 * sx, 5.0, 0.0, Region::Skull);
        }
        add("NOSE_BRIDGE".into(), 0.0, 5.0, 2.0, Region::Skull);
        for (s, sx) in [("L", 1.0f32), ("R", -1.0)] {
            for (k, (x, y)) in [
                (12.0, 18.0),
                (24.0, 21.0),
                (36.0, 22.0),
                (46.0, 20.0),
                (54.0, 16.0),
            ]
            .into_iter()
            .enumerate()
            {
                add(format!("BROW_{s}{}", k + 1), x * sx, y, 1.0, Region::Brow);
            }
        }
        add("NOSE_MID".into(), 0.0, -20.0, 14.0, Region::Nose);
        add("NOSE_TIP".into(), 0.0, -42.0, 28.0, Region::Nose);
        add("NOSE_ALA_L".into(), 16.0, -44.0, 8.0, Region::Nose);
        add("NOSE_ALA_R".into(), -16.0, -44.0, 8.0, Region::Nose);
        add("NOSE_BASE".into(), 0.0, -50.0, 14.0, Region::Nose);
        for (s, sx) in [("L", 1.0f32), ("R", -1.0)] {
            for (k, (x, y)) in [
                (30.0, -20.0),
                (45.0, -18.0),
                (58.0, -25.0),
                (28.0, -40.0),
                (42.0, -42.0),
                (56.0, -50.0),
                (38.0, -60.0),
                (52.0, -72.0),
            ]
            .into_iter()
            .enumerate()
            {
                add(format!("CHEEK_{s}{}", k + 1), x * sx, y, 0.0, Region::Cheek);
            }
            for (k, (x, y)) in [(20.0, -52.0), (27.0, -62.0), (32.0, -74.0)]
                .into_iter()
                .enumerate()
            {
                add(format!("NLF_{s}{}", k + 1), x * sx, y, 0.5, Region::Cheek);
            }
        }
        add("PHILTRUM_L".into(), 5.0, -57.0, 5.0, Region::UpperLip);
        add("PHILTRUM_R".into(), -5.0, -57.0, 5.0, Region::UpperLip);
        add("LIP_CORNER_L".into(), 25.0, -72.0, 0.0, Region::Corner);
        add("LIP_CORNER_R".into(), -25.0, -72.0, 0.0, Region::Corner);
        for (name, x) in [
            ("R2", -16.0f32),
            ("R1", -8.0),
            ("C", 0.0),
            ("L1", 8.0),
            ("L2", 16.0),
        ] {
            let lift = 6.0 - 0.012 * x * x;
            add(
                format!("ULIP_O_{name}"),
                x,
                -64.0 - 0.008 * x * x,
                lift,
                Region::UpperLip,
            );
            add(
                format!("LLIP_O_{name}"),
                x,
                -80.0 + 0.008 * x * x,
                lift,
                Region::LowerLip,
            );
        }
        for (name, x) in [("R2", -10.0f32), ("R1", -4.0), ("L1", 4.0), ("L2", 10.0)] {
            add(
                format!("ULIP_I_{name}"),
                x,
                -71.4,
                4.0,
                Region::UpperLipInner,
            );
            add(
                format!("LLIP_I_{name}"),
                x,
                -72.6,
                4.0,
                Region::LowerLipInner,
            );
        }
        add("MENTOLABIAL_C".into(), 0.0, -90.0, -1.0, Region::Jaw);
        add("MENTOLABIAL_L".into(), 14.0, -90.0, -1.0, Region::Jaw);
        add("MENTOLABIAL_R".into(), -14.0, -90.0, -1.0, Region::Jaw);
        add("CHIN_C".into(), 0.0, -108.0, 2.0, Region::Jaw);
        add("CHIN_L".into(), 15.0, -105.0, 1.0, Region::Jaw);
        add("CHIN_R".into(), -15.0, -105.0, 1.0, Region::Jaw);
        add("CHIN_LO".into(), 0.0, -118.0, -6.0, Region::Jaw);
        for (s, sx) in [("L", 1.0f32), ("R", -1.0)] {
            for (k, (x, y)) in [
                (28.0, -112.0),
                (42.0, -104.0),
                (54.0, -92.0),
                (62.0, -75.0),
                (66.0, -55.0),
            ]
            .into_iter()
            .enumerate()
            {
                add(format!("JAW_{s}{}", k + 1), x * sx, y, 0.0, Region::Jaw);
            }
        }
        add("TRAGUS_L".into(), 70.0, -22.0, 0.0, Region::Skull);
        add("TRAGUS_R".into(), -70.0, -22.0, 0.0, Region::Skull);
        // Tragus sits beside the ear, far behind the face surface.
        for mk in m.iter_mut().filter(|mk| mk.label.starts_with("TRAGUS")) {
            mk.rest[2] = 5.0;
        }
        // Eyelids: points on the eyeball, parametrised by lid angle.
        for (s, sx) in [("L", 1.0f32), ("R", -1.0)] {
            let centre = [32.0 * sx, 0.0, 72.0];
            for (k, dx) in [-10.0f32, 0.0, 10.0].into_iter().enumerate() {
                m.push(lid_marker(
                    format!("LID_UP_{s}{}", k + 1),
                    centre,
                    dx * sx,
                    0.55,
                    Region::UpperLid,
                ));
            }
            for (k, dx) in [-6.0f32, 6.0].into_iter().enumerate() {
                m.push(lid_marker(
                    format!("LID_LO_{s}{}", k + 1),
                    centre,
                    dx * sx,
                    -0.5,
                    Region::LowerLid,
                ));
            }
        }
        debug_assert_eq!(m.len(), MARKERS);
        Face {
            markers: m,
            pairs: PAIR_INDEX.to_vec(),
            layout: "default".into(),
        }
    }

    /// A face with its markers placed by a layout: each (label, place). Layouts without inner
    /// lip markers have no lip collision.
    pub fn with_markers(layout: &str, places: &[(&str, Place)]) -> Self {
        Face {
            markers: places.iter().map(|(l, p)| Marker::place(l, *p)).collect(),
            pairs: Vec::new(),
            layout: layout.into(),
        }
    }

    /// Marker labels in storage order.
    pub fn labels(&self) -> Vec<String> {
        self.markers.iter().map(|m| m.label.clone()).collect()
    }

    /// Labels of the markers rigid with the skull (for head stabilisation).
    pub fn stable_labels(&self) -> Vec<String> {
        self.markers
            .iter()
            .filter(|m| m.region == Region::Skull || m.tags & tag::UPPER_FOREHEAD != 0)
            .map(|m| m.label.clone())
            .collect()
    }

    /// Labels of the eyelid markers (the paper ignores them).
    pub fn eyelid_labels(&self) -> Vec<String> {
        self.markers
            .iter()
            .filter(|m| matches!(m.region, Region::UpperLid | Region::LowerLid))
            .map(|m| m.label.clone())
            .collect()
    }

    /// Rest pose, 3 values per marker.
    pub fn rest(&self) -> Vec<f32> {
        self.markers.iter().flat_map(|m| m.rest).collect()
    }

    /// Marker positions (head frame, mm) for control weights `w` (clamped to 0..1), written to
    /// `out` (3 per marker).
    pub fn deform(&self, w: &[f32; COUNT], out: &mut [f32]) {
        let c = |i: usize| w[i].clamp(0.0, 1.0);
        let side = |x: f32, l: usize, r: usize| {
            // Blend left and right controls smoothly across the mid-line.
            let a = 0.5 + 0.5 * (x / 6.0).tanh();
            a * c(l) + (1.0 - a) * c(r)
        };
        let jaw_open = c(S::JAW_OPEN);
        let theta = JAW_MAX_RAD * jaw_open;
        let (st, ct) = theta.sin_cos();
        let yaw = 0.07 * (c(S::JAW_LEFT) - c(S::JAW_RIGHT));
        let (sy, cy) = yaw.sin_cos();
        let jaw_fwd = 6.0 * c(S::JAW_FORWARD);
        let pucker = c(S::MOUTH_PUCKER);
        let funnel = c(S::MOUTH_FUNNEL);
        let press = 0.5 * (c(S::MOUTH_PRESS_L) + c(S::MOUTH_PRESS_R));
        let close = c(S::MOUTH_CLOSE);
        let mouth_lr = c(S::MOUTH_LEFT) - c(S::MOUTH_RIGHT);

        for (k, mk) in self.markers.iter().enumerate() {
            let [x0, y0, z0] = mk.rest;
            let (mut x, mut y, mut z) = (x0, y0, z0);
            let ax = x0.abs();
            let sx = if x0 >= 0.0 { 1.0 } else { -1.0 };
            if let Some((centre, dx, angle0)) = mk.lid {
                let (blink, wide, squint, look_up, look_down) = if x0 >= 0.0 {
                    (
                        c(S::EYE_BLINK_L),
                        c(S::EYE_WIDE_L),
                        c(S::EYE_SQUINT_L),
                        c(S::EYE_LOOK_UP_L),
                        c(S::EYE_LOOK_DOWN_L),
                    )
                } else {
                    (
                        c(S::EYE_BLINK_R),
                        c(S::EYE_WIDE_R),
                        c(S::EYE_SQUINT_R),
                        c(S::EYE_LOOK_UP_R),
                        c(S::EYE_LOOK_DOWN_R),
                    )
                };
                let cheek_sq = if x0 >= 0.0 {
                    c(S::CHEEK_SQUINT_L)
                } else {
                    c(S::CHEEK_SQUINT_R)
                };
                let angle = if mk.region == Region::UpperLid {
                    // Open at +0.55 rad above the eye's equator, closed just below it.
                    angle0 - 0.75 * blink * (2.0 - blink) + 0.18 * wide - 0.12 * squint
                        + 0.06 * look_up
                        - 0.1 * look_down
                } else {
                    angle0 + 0.2 * squint + 0.12 * cheek_sq + 0.08 * blink
                };
                let r = (EYE_R * EYE_R - dx * dx).max(1.0).sqrt() + 1.0;
                out[3 * k] = centre[0] + dx;
                out[3 * k + 1] = centre[1] + r * angle.sin();
                out[3 * k + 2] = centre[2] + r * angle.cos();
                continue;
            }

            // --- Mouth shaping (before the jaw carries the lower face).
            let mouth = gauss(x0, 30.0) * gauss(y0 + 72.0, 20.0);
            let corner = gauss(ax - 25.0, 13.0) * gauss(y0 + 72.0, 13.0);
            let lips = matches!(
                mk.region,
                Region::UpperLip
                    | Region::LowerLip
                    | Region::UpperLipInner
                    | Region::LowerLipInner
                    | Region::Corner
            );
            let upper = matches!(mk.region, Region::UpperLip | Region::UpperLipInner);
            let lower = matches!(mk.region, Region::LowerLip | Region::LowerLipInner);
            let inner = matches!(mk.region, Region::UpperLipInner | Region::LowerLipInner);

            let smile = side(x0, S::MOUTH_SMILE_L, S::MOUTH_SMILE_R);
            let frown = side(x0, S::MOUTH_FROWN_L, S::MOUTH_FROWN_R);
            let stretch = side(x0, S::MOUTH_STRETCH_L, S::MOUTH_STRETCH_R);
            let dimple = side(x0, S::MOUTH_DIMPLE_L, S::MOUTH_DIMPLE_R);
            let upper_up = side(x0, S::MOUTH_UPPER_UP_L, S::MOUTH_UPPER_UP_R);
            let lower_down = side(x0, S::MOUTH_LOWER_DOWN_L, S::MOUTH_LOWER_DOWN_R);
            let sneer = side(x0, S::NOSE_SNEER_L, S::NOSE_SNEER_R);
            let cheek_sq = side(x0, S::CHEEK_SQUINT_L, S::CHEEK_SQUINT_R);

            // Smile: corners travel out, up and back along a curve; the pull fades with distance.
            let pull = corner + 0.35 * mouth * (ax / 25.0).min(1.0);
            x += sx * pull * (10.0 * smile + 2.0 * smile * smile);
            y += pull * (9.0 * smile - 2.5 * smile * smile);
            // Frown, stretch, dimple: corners down, out, back.
            x += sx * pull * (1.5 * frown + 7.0 * stretch + 2.0 * dimple);
            y += pull * (-7.5 * frown - 2.0 * stretch);
            z -= pull * (3.0 * dimple + 2.0 * stretch);
            if upper {
                y += 5.0 * upper_up * gauss(ax - 8.0, 14.0) + 2.0 * c(S::MOUTH_SHRUG_UPPER);
                z -= 4.0 * c(S::MOUTH_ROLL_UPPER);
                if inner {
                    y -= 2.0 * c(S::MOUTH_ROLL_UPPER);
                }
            }
            if lower {
                y -= 5.0 * lower_down * gauss(ax - 8.0, 14.0);
                y += 3.0 * c(S::MOUTH_SHRUG_LOWER);
                z += 2.0 * c(S::MOUTH_SHRUG_LOWER) - 5.0 * c(S::MOUTH_ROLL_LOWER);
                y += 2.5 * c(S::MOUTH_ROLL_LOWER);
                z += 2.0 * c(S::TONGUE_OUT);
                // mouthClose raises the lower lip towards the upper one against an open jaw.
                y += 5.0 * close + 12.0 * close * jaw_open.min(0.6);
            }
            if mk.region == Region::Jaw && y0 > -100.0 && ax < 20.0 {
                // Mentalis: chin skin rises with a lower-lip shrug.
                y += 2.0 * c(S::MOUTH_SHRUG_LOWER);
            }
            if lips {
                // Pucker pulls the lips towards the mid-line and forward (multiplicative in x).
                let shrink = 1.0 - 0.38 * pucker - 0.15 * funnel;
                x *= shrink;
                z += 9.0 * pucker * mouth + 6.0 * funnel * mouth;
                if inner {
                    y += if upper { 3.0 * funnel } else { -3.0 * funnel };
                }
                z -= 1.2 * press;
                x += 6.0 * mouth_lr * mouth;
            }
            if mk.region == Region::Cheek || mk.region == Region::Corner {
                // Cheeks bulge with the smile, more than linearly; they rise with cheekSquint.
                let ck = gauss(ax - 45.0, 16.0) * gauss(y0 + 40.0, 20.0);
                z += ck * (7.0 * smile.powf(1.5) + 2.0 * cheek_sq + 8.0 * c(S::CHEEK_PUFF));
                y += ck * (3.0 * smile + 3.5 * cheek_sq);
                x += sx * ck * 4.0 * c(S::CHEEK_PUFF);
            }
            if mk.tags & tag::SNEER != 0 {
                y += 3.0 * sneer + 1.5 * upper_up;
            }

            // --- Brows and forehead.
            if matches!(mk.region, Region::Brow | Region::Forehead) {
                let inner_b = gauss(ax - 12.0, 14.0);
                let outer_b = gauss(ax - 50.0, 12.0);
                let fall = if mk.region == Region::Brow {
                    1.0
                } else {
                    0.4 * gauss(y0 - 30.0, 25.0)
                };
                let down = side(x0, S::BROW_DOWN_L, S::BROW_DOWN_R);
                let outer_up = side(x0, S::BROW_OUTER_UP_L, S::BROW_OUTER_UP_R);
                y += fall
                    * (10.0 * c(S::BROW_INNER_UP) * inner_b + 9.0 * outer_up * outer_b
                        - 7.0 * down);
                x -= sx * fall * 3.5 * down * inner_b;
                z += fall * 1.0 * down * inner_b;
            }
            if mk.tags & tag::UPPER_FOREHEAD != 0 {
                // The upper forehead is nearly, not perfectly, rigid.
                y += 0.6 * c(S::BROW_INNER_UP);
            }
            if mk.tags & tag::BRIDGE != 0 {
                y -= 0.8 * 0.5 * (c(S::BROW_DOWN_L) + c(S::BROW_DOWN_R));
            }

            // Skin slides over the skull: a marker moved in x, y keeps its height above the surface.
            if matches!(mk.region, Region::Brow | Region::Forehead | Region::Cheek) {
                z += surface(x, y) - surface(x0, y0);
            }
            let _ = mk.lift;

            // --- The jaw: rotation about the hinge, a forward slide and a sideways swing.
            if mk.jaw > 0.0 {
                let (py, pz) = (y - HINGE[1], z - HINGE[2]);
                let ry = py * ct - pz * st;
                let rz = py * st + pz * ct;
                let (rx, rz2) = (x * cy + rz * sy, -x * sy + rz * cy);
                let nx = rx;
                let ny = ry + HINGE[1];
                let nz = rz2 + HINGE[2] + jaw_fwd;
                x += mk.jaw * (nx - x);
                y += mk.jaw * (ny - y);
                z += mk.jaw * (nz - z);
            }
            out[3 * k] = x;
            out[3 * k + 1] = y;
            out[3 * k + 2] = z;
        }
        self.collide_lips(press, out);
    }

    /// Lips cannot pass through each other: where the lower inner lip rises above the upper one,
    /// both meet, compress and bulge forward; the outer lips follow part of the way.
    fn collide_lips(&self, press: f32, out: &mut [f32]) {
        for &(ui, li, uo, lo) in &self.pairs {
            let gap_min = 0.4 - 0.3 * press;
            let (uy, ly) = (out[3 * ui + 1], out[3 * li + 1]);
            let pen = ly - (uy - gap_min);
            if pen > 0.0 {
                // Soft contact: most of the overlap is taken by compression.
                let mid = 0.5 * (uy + ly);
                out[3 * ui + 1] = mid + 0.5 * gap_min;
                out[3 * li + 1] = mid - 0.5 * gap_min;
                let bulge = 0.6 * pen.sqrt() + 0.8 * press;
                out[3 * ui + 2] += bulge;
                out[3 * li + 2] += bulge;
                out[3 * uo + 1] += 0.3 * pen.min(6.0);
                out[3 * lo + 1] -= 0.3 * pen.min(6.0);
                out[3 * uo + 2] += 0.5 * bulge;
                out[3 * lo + 2] += 0.5 * bulge;
            }
        }
    }

    /// The linearised rig: per control, the displacement at weight 1 (secant from rest).
    pub fn linear_basis(&self) -> Vec<Vec<f32>> {
        let rest = self.rest();
        let mut out = vec![0f32; self.markers.len() * 3];
        (0..COUNT)
            .map(|k| {
                let mut w = [0f32; COUNT];
                w[k] = 1.0;
                self.deform(&w, &mut out);
                out.iter().zip(&rest).map(|(a, b)| a - b).collect()
            })
            .collect()
    }
}

/// (upper inner, lower inner, upper outer, lower outer) marker indices, in `Face::new` order.
const PAIR_INDEX: [(usize, usize, usize, usize); 4] = {
    // Forehead 9, temples 4, bridge 1, brows 10, nose 5, cheeks+NLF 22, philtrum 2, corners 2,
    // outer lips 10 (U/L interleaved: R2, R1, C, L1, L2), inner lips 8 (U/L interleaved).
    const OUTER: usize = 9 + 4 + 1 + 10 + 5 + 22 + 2 + 2;
    const INNER: usize = OUTER + 10;
    [
        (INNER, INNER + 1, OUTER + 2, OUTER + 3), // R2 inner with R1 outer
        (INNER + 2, INNER + 3, OUTER + 4, OUTER + 5), // R1 inner with C outer
        (INNER + 4, INNER + 5, OUTER + 4, OUTER + 5), // L1 inner with C outer
        (INNER + 6, INNER + 7, OUTER + 6, OUTER + 7), // L2 inner with L1 outer
    ]
};

fn lid_marker(label: String, centre: [f32; 3], dx: f32, angle: f32, region: Region) -> Marker {
    let r = (EYE_R * EYE_R - dx * dx).max(1.0).sqrt() + 1.0;
    let rest = [
        centre[0] + dx,
        centre[1] + r * angle.sin(),
        centre[2] + r * angle.cos(),
    ];
    Marker {
        label,
        rest,
        region,
        jaw: 0.0,
        lid: Some((centre, dx, angle)),
        lift: 0.0,
        tags: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn has_102_uniquely_labelled_markers_with_lids() {
        let f = Face::new();
        assert_eq!(f.markers.len(), MARKERS);
        let mut l = f.labels();
        l.sort();
        l.dedup();
        assert_eq!(l.len(), MARKERS);
        assert_eq!(f.eyelid_labels().len(), 10);
        assert!(f.stable_labels().len() >= 6);
        assert_eq!(f.markers[PAIR_INDEX[0].0].label, "ULIP_I_R2");
        assert_eq!(f.markers[PAIR_INDEX[0].1].label, "LLIP_I_R2");
        assert_eq!(f.markers[PAIR_INDEX[1].2].label, "ULIP_O_C");
        assert_eq!(f.markers[PAIR_INDEX[3].3].label, "LLIP_O_L1");
    }

    #[test]
    fn zero_weights_give_the_rest_pose() {
        let f = Face::new();
        let mut out = vec![0f32; MARKERS * 3];
        f.deform(&[0.0; COUNT], &mut out);
        for (a, b) in out.iter().zip(f.rest()) {
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn deformation_is_not_linear_in_the_controls() {
        let f = Face::new();
        let rest = f.rest();
        let mut a = vec![0f32; MARKERS * 3];
        let mut half = [0f32; COUNT];
        half[S::JAW_OPEN] = 0.5;
        f.deform(&half, &mut a);
        let mut full = [0f32; COUNT];
        full[S::JAW_OPEN] = 1.0;
        let mut b = vec![0f32; MARKERS * 3];
        f.deform(&full, &mut b);
        // Rotation: half the weight is not half the displacement, in every coordinate.
        let chin = f.labels().iter().position(|l| l == "CHIN_C").unwrap();
        let dz_half = a[3 * chin + 2] - rest[3 * chin + 2];
        let dz_full = b[3 * chin + 2] - rest[3 * chin + 2];
        assert!((dz_full - 2.0 * dz_half).abs() > 1.0, "{dz_half} {dz_full}");
        // Lips collide: closing past contact does not push the lower lip through.
        let mut w = [0f32; COUNT];
        w[S::MOUTH_CLOSE] = 1.0;
        w[S::JAW_OPEN] = 0.1;
        f.deform(&w, &mut a);
        let (ui, li, _, _) = PAIR_INDEX[1];
        assert!(a[3 * li + 1] < a[3 * ui + 1]);
    }
}
