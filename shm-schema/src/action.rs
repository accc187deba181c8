//! Joint action codec: one fan level per FCU packed into a base-4 number.
//!
//! `index = sum(level[j] * 4^j)`, zone 1 (j = 0) is the lowest digit (DESIGN.md).

use crate::SchemaError;

/// Zones (one FCU each) in the building.
pub const N_ZONES: usize = 7;
/// Fan levels per FCU: 0 (off), 1 (low), 2 (mid), 3 (high).
pub const N_LEVELS: usize = 4;
/// Size of the joint action space, 4^7.
pub const N_ACTIONS: usize = 1 << (2 * N_ZONES);

/// One joint action: the fan level of every FCU.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct JointAction(u16);

impl JointAction {
    /// All FCUs off.
    pub const OFF: JointAction = JointAction(0);
    /// All FCUs at high.
    pub const ALL_HIGH: JointAction = JointAction((N_ACTIONS - 1) as u16);

    /// From a joint index, checking its range.
    pub fn from_index(index: u32) -> Result<Self, SchemaError> {
        if (index as usize) < N_ACTIONS {
            Ok(JointAction(index as u16))
        } else {
            Err(SchemaError::ActionOutOfRange { index })
        }
    }

    /// From the level of each zone (zone 1 first), checking each level.
    pub fn from_levels(levels: [u8; N_ZONES]) -> Result<Self, SchemaError> {
        let mut index = 0u16;
        for (j, &level) in levels.iter().enumerate() {
            if level as usize >= N_LEVELS {
                return Err(SchemaError::LevelOutOfRange { zone: j + 1, level });
            }
            index |= (level as u16) << (2 * j);
        }
        Ok(JointAction(index))
    }

    /// The joint index, `0..16384`.
    #[inline]
    pub fn index(self) -> u16 {
        self.0
    }

    /// Fan level of zone `zone` (0-based).
    #[inline]
    pub fn level(self, zone: usize) -> u8 {
        ((self.0 >> (2 * zone)) & 0b11) as u8
    }

    /// Fan level of every zone, zone 1 first.
    pub fn levels(self) -> [u8; N_ZONES] {
        std::array::from_fn(|j| self.level(j))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_action_round_trips() {
        for i in 0..N_ACTIONS as u32 {
            let a = JointAction::from_index(i).unwrap();
            let levels = a.levels();
            assert_eq!(JointAction::from_levels(levels).unwrap(), a);
            let rebuilt: u32 = levels
                .iter()
                .enumerate()
                .map(|(j, &l)| l as u32 * 4u32.pow(j as u32))
                .sum();
            assert_eq!(rebuilt, i);
        }
    }

    #[test]
    fn zone_one_is_the_lowest_digit() {
        let a = JointAction::from_levels([3, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(a.index(), 3);
        let b = JointAction::from_levels([0, 1, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(b.index(), 4);
        let c = JointAction::from_levels([0, 0, 0, 0, 0, 0, 1]).unwrap();
        assert_eq!(c.index(), 4096);
    }

    #[test]
    fn out_of_range_is_rejected() {
        assert_eq!(
            JointAction::from_index(16384),
            Err(SchemaError::ActionOutOfRange { index: 16384 })
        );
        let err = JointAction::from_levels([0, 0, 4, 0, 0, 0, 0]).unwrap_err();
        assert_eq!(err, SchemaError::LevelOutOfRange { zone: 3, level: 4 });
        assert!(err.to_string().contains("zone 3"));
    }
}
