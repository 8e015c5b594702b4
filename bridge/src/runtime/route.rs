//! Routing between boat links and ground-station links, as a pure function.
//!
//! Rules (after mavlink-router's `accept_msg`): every link learns which system ids are behind it
//! from what it receives; a boat's frames go to its boat task and, unchanged, to every ground
//! station; a ground station's frame addressed to a boat goes to the links where that boat was
//! seen, a broadcast goes to every other link, one addressed to the bridge stays local; nothing
//! is ever sent back on the link it came from.
//!
//! Boats are keyed by (link, system id): MAVLink system ids are 8-bit, so a swarm of more than
//! about 250 boats reuses them on different links (one radio or network per group of boats, ids
//! unique within each; docs/performance.md, "System ids").

use std::collections::{BTreeSet, HashMap};

/// Index of a link (an endpoint with its socket) in the bridge.
pub type LinkId = usize;

/// What a link is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkRole {
    /// Carries one or more boats.
    Boat,
    /// A ground-station endpoint.
    Gcs,
}

/// What kind of frame it is, as far as routing cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    /// A ground station changing a boat's telemetry rates (REQUEST_DATA_STREAM, or
    /// MAV_CMD_SET_MESSAGE_INTERVAL for a stream the bridge controls on): the bridge needs its
    /// own rates, so these do not reach the boats.
    StreamRate,
    /// Anything else.
    Other,
}

/// Where one received frame goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Route {
    /// Nobody wants it.
    Drop,
    /// To a boat task (index 0-based) and forwarded unchanged to these links.
    Boat { boat: usize, forward: Vec<LinkId> },
    /// To the bridge itself (commands addressed to its system id) and forwarded to these links.
    Bridge { forward: Vec<LinkId> },
    /// Only forwarded.
    Forward(Vec<LinkId>),
}

/// The routing state: link roles, boats' system ids, and where each system id was seen.
#[derive(Debug, Clone)]
pub struct RouteTable {
    roles: Vec<LinkRole>,
    boat_by_key: HashMap<(LinkId, u8), usize>,
    boat_sysids: BTreeSet<u8>,
    bridge_sysid: u8,
    seen: HashMap<u8, BTreeSet<LinkId>>,
}

impl RouteTable {
    /// `roles[link]` for every link; `boats[boat]` the boats' (link, system id).
    #[must_use]
    pub fn new(roles: Vec<LinkRole>, boats: &[(LinkId, u8)], bridge_sysid: u8) -> Self {
        Self {
            roles,
            boat_by_key: boats.iter().enumerate().map(|(i, k)| (*k, i)).collect(),
            boat_sysids: boats.iter().map(|k| k.1).collect(),
            bridge_sysid,
            seen: HashMap::new(),
        }
    }

    /// Links of one role.
    #[must_use]
    pub fn links(&self, role: LinkRole) -> Vec<LinkId> {
        (0..self.roles.len())
            .filter(|l| self.roles[*l] == role)
            .collect()
    }

    /// Remember that `sysid` is behind `link`.
    pub fn learn(&mut self, link: LinkId, sysid: u8) {
        self.seen.entry(sysid).or_default().insert(link);
    }

    /// Links where `sysid` has been seen.
    #[must_use]
    pub fn seen_on(&self, sysid: u8) -> Vec<LinkId> {
        self.seen
            .get(&sysid)
            .map(|s| s.iter().copied().collect())
            .unwrap_or_default()
    }

    /// Route a frame from (`src_sysid`, `src_compid`) received on `from`, addressed to
    /// `target` (`None` or system 0 = broadcast). Call [`Self::learn`] first.
    #[must_use]
    pub fn route(
        &self,
        from: LinkId,
        src_sysid: u8,
        src_compid: u8,
        target: Option<(u8, u8)>,
        kind: FrameKind,
    ) -> Route {
        let _ = src_compid;
        let Some(role) = self.roles.get(from).copied() else {
            return Route::Drop;
        };
        let others = |role: LinkRole| -> Vec<LinkId> {
            self.links(role)
                .into_iter()
                .filter(|l| *l != from)
                .collect()
        };
        match role {
            LinkRole::Boat => {
                let forward = others(LinkRole::Gcs);
                match self.boat_by_key.get(&(from, src_sysid)) {
                    Some(boat) => Route::Boat {
                        boat: *boat,
                        forward,
                    },
                    None if forward.is_empty() => Route::Drop,
                    None => Route::Forward(forward),
                }
            }
            LinkRole::Gcs => {
                let target_sys = target.map_or(0, |t| t.0);
                if target_sys == self.bridge_sysid {
                    return Route::Bridge { forward: vec![] };
                }
                let to_boat = target_sys == 0 || self.boat_sysids.contains(&target_sys);
                if kind == FrameKind::StreamRate && to_boat {
                    return Route::Drop;
                }
                if target_sys == 0 {
                    let mut forward = others(LinkRole::Boat);
                    forward.extend(others(LinkRole::Gcs));
                    return Route::Bridge { forward };
                }
                let forward: Vec<LinkId> = self
                    .seen_on(target_sys)
                    .into_iter()
                    .filter(|l| *l != from)
                    .collect();
                if forward.is_empty() {
                    Route::Drop
                } else {
                    Route::Forward(forward)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Links 0, 1: boats 1 and 2 (sysids 1, 2); link 2: boat 3; links 3, 4: ground stations.
    fn table() -> RouteTable {
        let mut t = RouteTable::new(
            vec![
                LinkRole::Boat,
                LinkRole::Boat,
                LinkRole::Boat,
                LinkRole::Gcs,
                LinkRole::Gcs,
            ],
            &[(0, 1), (1, 2), (2, 3)],
            200,
        );
        t.learn(0, 1);
        t.learn(1, 2);
        t.learn(2, 3);
        t.learn(3, 255);
        t.learn(4, 254);
        t
    }

    #[test]
    fn boat_telemetry_goes_to_its_task_and_every_gcs() {
        assert_eq!(
            table().route(1, 2, 1, None, FrameKind::Other),
            Route::Boat {
                boat: 1,
                forward: vec![3, 4]
            }
        );
    }

    #[test]
    fn gcs_command_reaches_only_the_addressed_boat() {
        assert_eq!(
            table().route(3, 255, 190, Some((3, 1)), FrameKind::Other),
            Route::Forward(vec![2])
        );
    }

    #[test]
    fn gcs_broadcast_goes_everywhere_but_back() {
        assert_eq!(
            table().route(4, 254, 190, None, FrameKind::Other),
            Route::Bridge {
                forward: vec![0, 1, 2, 3]
            }
        );
    }

    #[test]
    fn command_to_the_bridge_stays_local() {
        assert_eq!(
            table().route(3, 255, 190, Some((200, 191)), FrameKind::Other),
            Route::Bridge { forward: vec![] }
        );
    }

    #[test]
    fn never_back_where_it_came_from() {
        let mut t = table();
        // The boat's sysid also appears on the GCS link (a GCS relaying it): not sent back.
        t.learn(3, 2);
        assert_eq!(
            t.route(3, 255, 190, Some((2, 1)), FrameKind::Other),
            Route::Forward(vec![1])
        );
        t.learn(3, 9);
        assert_eq!(
            t.route(3, 255, 190, Some((9, 1)), FrameKind::Other),
            Route::Drop
        );
    }

    #[test]
    fn gcs_stream_rate_changes_do_not_reach_driven_boats() {
        assert_eq!(
            table().route(3, 255, 190, Some((2, 1)), FrameKind::StreamRate),
            Route::Drop
        );
        assert_eq!(
            table().route(3, 255, 190, None, FrameKind::StreamRate),
            Route::Drop
        );
        // A boat's own stream-rate traffic (an ack, say) still goes to the ground stations.
        assert_eq!(
            table().route(1, 2, 1, None, FrameKind::StreamRate),
            Route::Boat {
                boat: 1,
                forward: vec![3, 4]
            }
        );
    }

    /// Scale swarms reuse system ids on different links: the link tells the boats apart.
    #[test]
    fn same_sysid_on_two_links_is_two_boats() {
        let t = RouteTable::new(vec![LinkRole::Boat, LinkRole::Boat], &[(0, 7), (1, 7)], 250);
        for (link, boat) in [(0, 0), (1, 1)] {
            assert_eq!(
                t.route(link, 7, 1, None, FrameKind::Other),
                Route::Boat {
                    boat,
                    forward: vec![]
                }
            );
        }
    }

    #[test]
    fn unknown_target_is_dropped() {
        assert_eq!(
            table().route(3, 255, 190, Some((42, 1)), FrameKind::Other),
            Route::Drop
        );
    }

    #[test]
    fn unknown_system_on_a_boat_link_is_forwarded_to_gcs() {
        assert_eq!(
            table().route(0, 77, 1, None, FrameKind::Other),
            Route::Forward(vec![3, 4])
        );
    }
}
