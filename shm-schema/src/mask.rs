//! Mask codec: which fan levels each FCU may take.
//!
//! Bit `4*j + l` set means level `l` is allowed for zone `j+1` (DESIGN.md). The allowed
//! joint set is the Cartesian product of the per-zone sets, so its size is the product of
//! the per-zone popcounts, membership is a per-zone test, and a uniform sample of the joint
//! set is an independent uniform draw per zone.

use crate::action::{JointAction, N_ACTIONS, N_LEVELS, N_ZONES};
use crate::{Rng, SchemaError};

const ZONE_BITS: u32 = 0xF;
const ALL_BITS: u32 = (1 << (N_ZONES * N_LEVELS)) - 1;

/// A validated 28-bit mask: every zone allows at least one level.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Mask(u32);

impl Mask {
    /// Every level allowed for every FCU (no masking).
    pub const FULL: Mask = Mask(ALL_BITS);

    /// Validate raw bits, e.g. from the wire or from a parser.
    pub fn new(bits: u32) -> Result<Self, SchemaError> {
        let extra = bits & !ALL_BITS;
        if extra != 0 {
            return Err(SchemaError::MaskBitsAbove28 { bits, extra });
        }
        for zone in 0..N_ZONES {
            if (bits >> (4 * zone)) & ZONE_BITS == 0 {
                return Err(SchemaError::MaskEmptyZone {
                    bits,
                    zone: zone + 1,
                });
            }
        }
        Ok(Mask(bits))
    }

    /// From one 4-bit level set per zone (bit `l` = level `l` allowed), zone 1 first.
    pub fn from_zone_sets(sets: [u8; N_ZONES]) -> Result<Self, SchemaError> {
        // A set above 4 bits would spill into the next zone: name the offending level.
        if let Some(zone) = sets.iter().position(|&s| s > 0xF) {
            return Err(SchemaError::LevelOutOfRange {
                zone: zone + 1,
                level: (7 - sets[zone].leading_zeros()) as u8,
            });
        }
        let mut bits = 0u32;
        for (zone, &set) in sets.iter().enumerate() {
            bits |= (set as u32) << (4 * zone);
        }
        Mask::new(bits)
    }

    /// From per-zone lists of allowed levels (zone 1 first).
    pub fn from_level_lists(lists: &[&[u8]; N_ZONES]) -> Result<Self, SchemaError> {
        let mut sets = [0u8; N_ZONES];
        for (zone, list) in lists.iter().enumerate() {
            for &level in list.iter() {
                if level as usize >= N_LEVELS {
                    return Err(SchemaError::LevelOutOfRange {
                        zone: zone + 1,
                        level,
                    });
                }
                sets[zone] |= 1 << level;
            }
        }
        Mask::from_zone_sets(sets)
    }

    /// The mask that allows exactly one joint action.
    pub fn singleton(action: JointAction) -> Mask {
        let mut bits = 0u32;
        for zone in 0..N_ZONES {
            bits |= 1 << (4 * zone + action.level(zone) as usize);
        }
        Mask(bits)
    }

    /// The raw 28 bits.
    #[inline]
    pub fn bits(self) -> u32 {
        self.0
    }

    /// The 4-bit level set of `zone` (0-based).
    #[inline]
    pub fn zone_set(self, zone: usize) -> u8 {
        ((self.0 >> (4 * zone)) & ZONE_BITS) as u8
    }

    /// The allowed levels of `zone` (0-based), ascending.
    pub fn zone_levels(self, zone: usize) -> impl Iterator<Item = u8> {
        let set = self.zone_set(zone);
        (0..N_LEVELS as u8).filter(move |&l| set & (1 << l) != 0)
    }

    /// Is `level` allowed for `zone` (0-based)?
    #[inline]
    pub fn allows(self, zone: usize, level: u8) -> bool {
        level < N_LEVELS as u8 && self.0 & (1 << (4 * zone + level as usize)) != 0
    }

    /// Number of allowed levels of `zone` (0-based).
    #[inline]
    pub fn zone_count(self, zone: usize) -> u32 {
        self.zone_set(zone).count_ones()
    }

    /// Size of the allowed joint set, the product of the per-zone counts.
    pub fn product_size(self) -> u32 {
        (0..N_ZONES).map(|z| self.zone_count(z)).product()
    }

    /// Share of the 16,384 joint actions that the mask keeps.
    pub fn remaining_share(self) -> f64 {
        self.product_size() as f64 / N_ACTIONS as f64
    }

    /// Is the joint action inside the mask?
    #[inline]
    pub fn contains(self, action: JointAction) -> bool {
        (0..N_ZONES).all(|z| self.allows(z, action.level(z)))
    }

    /// The allowed joint actions in increasing index order, without allocating.
    pub fn iter(self) -> MaskIter {
        let levels: [[u8; N_LEVELS]; N_ZONES] = std::array::from_fn(|z| {
            let mut out = [0u8; N_LEVELS];
            for (i, l) in self.zone_levels(z).enumerate() {
                out[i] = l;
            }
            out
        });
        let counts: [u8; N_ZONES] = std::array::from_fn(|z| self.zone_count(z) as u8);
        MaskIter {
            levels,
            counts,
            digit: [0; N_ZONES],
            done: false,
        }
    }

    /// A joint action drawn uniformly from the allowed set, without enumerating it:
    /// the set is a Cartesian product, so one uniform draw per zone is uniform overall.
    pub fn sample(self, rng: &mut Rng) -> JointAction {
        let mut index = 0u16;
        for zone in 0..N_ZONES {
            let set = self.zone_set(zone);
            let pick = rng.below(set.count_ones() as u64) as u32;
            // The pick-th set bit of `set`.
            let mut remaining = set;
            for _ in 0..pick {
                remaining &= remaining - 1;
            }
            let level = remaining.trailing_zeros() as u16;
            index |= level << (2 * zone);
        }
        // Every zone set is non-empty (checked at construction), so the index is in range.
        JointAction::from_index(index as u32).unwrap_or(JointAction::OFF)
    }

    /// Fill `out` (one entry per joint action) with 0 where allowed and `-penalty`
    /// elsewhere: the additive mask applied to Q-values.
    pub fn write_additive(self, penalty: f32, out: &mut [f32; N_ACTIONS]) {
        // Per-zone lookup of the additive contribution, then sum over digits: a joint
        // action is allowed only if all seven digits are, so a single disallowed digit
        // marks it. Built digit by digit in blocks, so this is a few streaming passes.
        out[0] = 0.0;
        let mut len = 1usize;
        for zone in 0..N_ZONES {
            // Block for digit `zone`: entries [l*len, (l+1)*len) have level l in this zone.
            for l in (1..N_LEVELS).rev() {
                let (head, tail) = out.split_at_mut(l * len);
                tail[..len].copy_from_slice(&head[..len]);
            }
            for l in 0..N_LEVELS {
                if !self.allows(zone, l as u8) {
                    for v in &mut out[l * len..(l + 1) * len] {
                        *v = -penalty;
                    }
                }
            }
            len *= N_LEVELS;
        }
    }

    /// The additive mask as a new vector (see [`Mask::write_additive`]).
    pub fn to_additive(self, penalty: f32) -> Vec<f32> {
        let mut out = Box::new([0f32; N_ACTIONS]);
        self.write_additive(penalty, &mut out);
        out.to_vec()
    }
}

impl std::fmt::Display for Mask {
    /// `FCU_1:[0,1] FCU_2:[3] ...`
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for zone in 0..N_ZONES {
            if zone > 0 {
                f.write_str(" ")?;
            }
            write!(f, "FCU_{}:[", zone + 1)?;
            for (i, l) in self.zone_levels(zone).enumerate() {
                if i > 0 {
                    f.write_str(",")?;
                }
                write!(f, "{l}")?;
            }
            f.write_str("]")?;
        }
        Ok(())
    }
}

/// Iterator over the allowed joint actions of a [`Mask`], increasing index.
pub struct MaskIter {
    levels: [[u8; N_LEVELS]; N_ZONES],
    counts: [u8; N_ZONES],
    digit: [u8; N_ZONES],
    done: bool,
}

impl Iterator for MaskIter {
    type Item = JointAction;

    fn next(&mut self) -> Option<JointAction> {
        if self.done {
            return None;
        }
        let mut index = 0u16;
        for zone in 0..N_ZONES {
            index |= (self.levels[zone][self.digit[zone] as usize] as u16) << (2 * zone);
        }
        // Odometer with zone 1 the fastest digit: since zone 1 is the lowest base-4 digit
        // and each zone's levels are ascending, this visits indices in increasing order.
        let mut zone = 0;
        loop {
            if zone == N_ZONES {
                self.done = true;
                break;
            }
            self.digit[zone] += 1;
            if self.digit[zone] < self.counts[zone] {
                break;
            }
            self.digit[zone] = 0;
            zone += 1;
        }
        JointAction::from_index(index as u32).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn some_masks() -> Vec<Mask> {
        let mut rng = Rng::seed_from_u64(42);
        let mut out = vec![Mask::FULL, Mask::singleton(JointAction::ALL_HIGH)];
        for _ in 0..200 {
            let sets: [u8; N_ZONES] = std::array::from_fn(|_| 1 + rng.below(15) as u8);
            out.push(Mask::from_zone_sets(sets).unwrap());
        }
        out
    }

    #[test]
    fn product_size_matches_enumeration() {
        for mask in some_masks() {
            let listed: Vec<_> = mask.iter().collect();
            assert_eq!(listed.len() as u32, mask.product_size());
            let brute: Vec<_> = (0..N_ACTIONS as u32)
                .map(|i| JointAction::from_index(i).unwrap())
                .filter(|&a| mask.contains(a))
                .collect();
            assert_eq!(listed, brute, "iteration must be increasing and complete");
        }
        assert_eq!(Mask::FULL.product_size(), 16384);
        assert_eq!(Mask::singleton(JointAction::OFF).product_size(), 1);
    }

    #[test]
    fn additive_mask_agrees_with_membership() {
        let mut out = Box::new([0f32; N_ACTIONS]);
        for mask in some_masks().into_iter().take(40) {
            mask.write_additive(1e9, &mut out);
            for i in 0..N_ACTIONS {
                let a = JointAction::from_index(i as u32).unwrap();
                let expected = if mask.contains(a) { 0.0 } else { -1e9 };
                assert_eq!(out[i], expected, "mask {mask} action {i}");
            }
        }
    }

    #[test]
    fn sampling_stays_inside_and_is_uniform() {
        // 2 * 3 * 1 * 4 * 2 * 1 * 3 = 144 allowed actions.
        let mask =
            Mask::from_zone_sets([0b0101, 0b1110, 0b0100, 0xF, 0b1001, 0b0001, 0b0111]).unwrap();
        assert_eq!(mask.product_size(), 144);
        let allowed: Vec<_> = mask.iter().collect();
        let mut counts = vec![0u32; N_ACTIONS];
        let mut rng = Rng::seed_from_u64(2024);
        let per_cell = 200u32;
        let n = per_cell * 144;
        for _ in 0..n {
            let a = mask.sample(&mut rng);
            assert!(mask.contains(a), "sampled {a:?} outside {mask}");
            counts[a.index() as usize] += 1;
        }
        let expected = per_cell as f64;
        let chi2: f64 = allowed
            .iter()
            .map(|a| {
                let d = counts[a.index() as usize] as f64 - expected;
                d * d / expected
            })
            .sum();
        // 143 degrees of freedom: the 0.1 % upper critical value is 198.8.
        assert!(
            chi2 < 198.8,
            "chi-square {chi2:.1} over 143 dof: not uniform"
        );
        // And it must not be suspiciously perfect either (0.1 % lower critical value 98.6).
        assert!(
            chi2 > 98.6,
            "chi-square {chi2:.1}: too regular for a random sampler"
        );
    }

    #[test]
    fn invalid_masks_are_rejected_with_clear_errors() {
        let err = Mask::new(0x1000_0000 | Mask::FULL.bits()).unwrap_err();
        assert!(matches!(err, SchemaError::MaskBitsAbove28 { .. }));
        assert!(err.to_string().contains("28 bits"), "{err}");

        let bits = Mask::FULL.bits() & !(0xF << 8); // zone 3 empty
        let err = Mask::new(bits).unwrap_err();
        assert_eq!(err, SchemaError::MaskEmptyZone { bits, zone: 3 });
        assert!(err.to_string().contains("zone 3"), "{err}");

        assert!(Mask::new(0).is_err());
        assert!(Mask::from_zone_sets([0x1F, 1, 1, 1, 1, 1, 1]).is_err());
        assert!(Mask::from_level_lists(&[&[0], &[1], &[2], &[3], &[4], &[0], &[0]]).is_err());
    }

    #[test]
    fn display_lists_sets() {
        let mask =
            Mask::from_level_lists(&[&[0, 1], &[3], &[0], &[1, 2], &[0], &[0], &[2]]).unwrap();
        assert_eq!(
            mask.to_string(),
            "FCU_1:[0,1] FCU_2:[3] FCU_3:[0] FCU_4:[1,2] FCU_5:[0] FCU_6:[0] FCU_7:[2]"
        );
    }
}
