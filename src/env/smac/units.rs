//! Unit data from SC2 (Normal game speed; see docs/env.md).

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub enum UnitKind {
    Marine,
    Marauder,
    Medivac,
    Stalker,
    Zealot,
    Colossus,
    Zergling,
    Baneling,
    Hydralisk,
    SpineCrawler,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Race {
    Terran,
    Protoss,
    Zerg,
}

/// Static data of one unit type. Times in seconds and speeds in units per second, at Normal speed.
#[derive(Clone, Copy, Debug)]
pub struct UnitStats {
    pub health: f32,
    pub shield: f32,
    pub armor: f32,
    /// Damage per hit (heal per second for the medivac).
    pub damage: f32,
    /// Hits per attack (zealot, colossus: 2).
    pub hits: u32,
    /// Extra damage per hit against light (`bonus_light`) or armored targets.
    pub bonus: f32,
    pub bonus_vs_light: bool,
    pub cooldown_s: f32,
    /// Weapon range, edge to edge (heal range for the medivac).
    pub range: f32,
    pub speed: f32,
    pub radius: f32,
    pub light: bool,
    pub armored: bool,
    pub bio: bool,
    pub air: bool,
    /// SMACv2 sight range.
    pub sight: f32,
    /// Cooldown normaliser of SMAC's state, in game loops.
    pub max_cd: f32,
    pub race: Race,
}

impl UnitKind {
    pub fn stats(self) -> UnitStats {
        use UnitKind::*;
        let base = UnitStats {
            health: 0.0,
            shield: 0.0,
            armor: 0.0,
            damage: 0.0,
            hits: 1,
            bonus: 0.0,
            bonus_vs_light: false,
            cooldown_s: 1.0,
            range: 0.1,
            speed: 2.25,
            radius: 0.5,
            light: false,
            armored: false,
            bio: false,
            air: false,
            sight: 9.0,
            max_cd: 15.0,
            race: Race::Terran,
        };
        match self {
            Marine => UnitStats {
                health: 45.0,
                damage: 6.0,
                cooldown_s: 0.861,
                range: 5.0,
                radius: 0.375,
                light: true,
                bio: true,
                sight: 9.0,
                max_cd: 15.0,
                ..base
            },
            Marauder => UnitStats {
                health: 125.0,
                armor: 1.0,
                damage: 10.0,
                bonus: 10.0,
                cooldown_s: 1.5,
                range: 6.0,
                radius: 0.5625,
                armored: true,
                bio: true,
                sight: 10.0,
                max_cd: 25.0,
                ..base
            },
            Medivac => UnitStats {
                health: 150.0,
                armor: 1.0,
                damage: 9.0,
                cooldown_s: 0.0,
                range: 4.0,
                speed: 2.75,
                radius: 0.75,
                armored: true,
                air: true,
                sight: 11.0,
                max_cd: 200.0,
                ..base
            },
            Stalker => UnitStats {
                health: 80.0,
                shield: 80.0,
                armor: 1.0,
                damage: 13.0,
                bonus: 5.0,
                cooldown_s: 1.87,
                range: 6.0,
                speed: 2.953,
                radius: 0.625,
                armored: true,
                sight: 10.0,
                max_cd: 35.0,
                race: Race::Protoss,
                ..base
            },
            Zealot => UnitStats {
                health: 100.0,
                shield: 50.0,
                armor: 1.0,
                damage: 8.0,
                hits: 2,
                cooldown_s: 1.2,
                range: 0.1,
                radius: 0.5,
                light: true,
                bio: true,
                sight: 9.0,
                max_cd: 22.0,
                race: Race::Protoss,
                ..base
            },
            Colossus => UnitStats {
                health: 200.0,
                shield: 150.0,
                armor: 1.0,
                damage: 10.0,
                hits: 2,
                bonus: 5.0,
                bonus_vs_light: true,
                cooldown_s: 1.5,
                range: 7.0,
                radius: 1.0,
                armored: true,
                sight: 10.0,
                max_cd: 24.0,
                race: Race::Protoss,
                ..base
            },
            Zergling => UnitStats {
                health: 35.0,
                damage: 5.0,
                cooldown_s: 0.696,
                range: 0.1,
                speed: 2.953,
                radius: 0.375,
                light: true,
                bio: true,
                sight: 8.0,
                max_cd: 11.0,
                race: Race::Zerg,
                ..base
            },
            Baneling => UnitStats {
                health: 30.0,
                damage: 16.0,
                bonus: 19.0,
                bonus_vs_light: true,
                cooldown_s: 0.0,
                range: 0.25,
                speed: 2.5,
                radius: 0.375,
                bio: true,
                sight: 8.0,
                max_cd: 1.0,
                race: Race::Zerg,
                ..base
            },
            Hydralisk => UnitStats {
                health: 90.0,
                damage: 12.0,
                cooldown_s: 0.825,
                range: 5.0,
                radius: 0.625,
                light: true,
                bio: true,
                sight: 9.0,
                max_cd: 10.0,
                race: Race::Zerg,
                ..base
            },
            SpineCrawler => UnitStats {
                health: 300.0,
                armor: 2.0,
                damage: 25.0,
                bonus: 5.0,
                cooldown_s: 1.85,
                range: 7.0,
                speed: 0.0,
                radius: 1.125,
                armored: true,
                bio: true,
                sight: 11.0,
                max_cd: 28.0,
                race: Race::Zerg,
                ..base
            },
        }
    }

    /// Parses the unit names used in the map files ("Marine_RL", "Colosus_RL", "SpineCrawler", ...).
    pub fn from_map_name(name: &str) -> Option<UnitKind> {
        let base = name.trim_end_matches("_RL").to_ascii_lowercase();
        Some(match base.as_str() {
            "marine" => UnitKind::Marine,
            "marauder" => UnitKind::Marauder,
            "medivac" => UnitKind::Medivac,
            "stalker" => UnitKind::Stalker,
            "zealot" => UnitKind::Zealot,
            "colossus" | "colosus" => UnitKind::Colossus,
            "zergling" => UnitKind::Zergling,
            "baneling" => UnitKind::Baneling,
            "hydralisk" => UnitKind::Hydralisk,
            "spinecrawler" => UnitKind::SpineCrawler,
            _ => return None,
        })
    }

    pub fn short(self) -> &'static str {
        use UnitKind::*;
        match self {
            Marine => "m",
            Marauder => "M",
            Medivac => "V",
            Stalker => "s",
            Zealot => "z",
            Colossus => "c",
            Zergling => "zg",
            Baneling => "b",
            Hydralisk => "h",
            SpineCrawler => "sc",
        }
    }
}
