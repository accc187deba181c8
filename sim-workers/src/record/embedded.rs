//! The copy of `data/building-2021-08` compiled into the binary: the main record
//! (`history/*.csv.gz`), the weather file and the one-day occupancy profiles. Not
//! `history-raw/` (test input only), not `topology/`, not the activity sheets.

macro_rules! embed {
    ($($rel:literal),* $(,)?) => {
        /// (path relative to `data/building-2021-08`, file bytes as stored)
        pub(super) static FILES: &[(&str, &[u8])] = &[
            $(($rel, include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/../data/building-2021-08/", $rel)))),*
        ];
    };
}

embed!(
    "history/room_1.csv.gz",
    "history/room_2.csv.gz",
    "history/room_3.csv.gz",
    "history/room_4.csv.gz",
    "history/room_5.csv.gz",
    "history/room_6.csv.gz",
    "history/room_7.csv.gz",
    "history/pump_1.csv.gz",
    "history/heatpump_1.csv.gz",
    "weather/climate_hourly.csv",
    "occupancy/oneday_room_1.csv",
    "occupancy/oneday_room_2.csv",
    "occupancy/oneday_room_3.csv",
    "occupancy/oneday_room_4.csv",
    "occupancy/oneday_room_5.csv",
    "occupancy/oneday_room_6.csv",
    "occupancy/oneday_room_7.csv",
    "occupancy/oneday_room_8.csv",
);

/// The embedded bytes of `rel`, if embedded.
pub(super) fn get(rel: &str) -> Option<&'static [u8]> {
    FILES.iter().find(|(r, _)| *r == rel).map(|(_, b)| *b)
}
