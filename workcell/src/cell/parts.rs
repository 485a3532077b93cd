//! What each collider is, stored in its `user_data`, so that contact pairs can be classified
//! without a lookup table: the contact penalty (eq. 3.9) and the safety count need to know who
//! touched whom.

use rapier3d::prelude::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Floor,
    /// The fixed robot base and pedestal.
    Pedestal,
    /// 0: pick stand, 1: place stand.
    Stand(u8),
    Pallet(u8),
    ArmLink(u8),
    Palm,
    Finger(u8),
}

impl Part {
    pub fn encode(self) -> u128 {
        let (kind, index) = match self {
            Part::Floor => (0u128, 0u8),
            Part::Pedestal => (1, 0),
            Part::Stand(i) => (2, i),
            Part::Pallet(i) => (3, i),
            Part::ArmLink(i) => (4, i),
            Part::Palm => (5, 0),
            Part::Finger(i) => (6, i),
        };
        (kind << 8) | index as u128
    }

    pub fn decode(v: u128) -> Part {
        let index = (v & 0xff) as u8;
        match v >> 8 {
            0 => Part::Floor,
            1 => Part::Pedestal,
            2 => Part::Stand(index),
            3 => Part::Pallet(index),
            4 => Part::ArmLink(index),
            5 => Part::Palm,
            _ => Part::Finger(index),
        }
    }

    /// The robot or its gripper.
    pub fn is_robot(self) -> bool {
        matches!(self, Part::ArmLink(_) | Part::Palm | Part::Finger(_))
    }
}

/// Collision groups: the arm and gripper do not collide with each other or with the pedestal
/// they stand on; everything else collides with everything.
pub mod groups {
    use super::*;
    pub const WORLD: Group = Group::GROUP_1;
    pub const PALLETS: Group = Group::GROUP_2;
    pub const ROBOT: Group = Group::GROUP_3;
    pub const PEDESTAL: Group = Group::GROUP_4;

    pub fn world() -> InteractionGroups {
        InteractionGroups::new(WORLD, PALLETS.union(ROBOT), InteractionTestMode::And)
    }
    pub fn pallets() -> InteractionGroups {
        InteractionGroups::new(PALLETS, Group::ALL, InteractionTestMode::And)
    }
    pub fn robot() -> InteractionGroups {
        InteractionGroups::new(ROBOT, WORLD.union(PALLETS), InteractionTestMode::And)
    }
    pub fn pedestal() -> InteractionGroups {
        InteractionGroups::new(PEDESTAL, PALLETS, InteractionTestMode::And)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        for p in [Part::Floor, Part::Pedestal, Part::Stand(1), Part::Pallet(19), Part::ArmLink(5), Part::Palm, Part::Finger(2)] {
            assert_eq!(Part::decode(p.encode()), p);
        }
    }
}
