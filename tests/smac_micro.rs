//! Are the study's hard maps winnable in the native simulator, and by what? On 2m_vs_1z, 2s_vs_1sc and
//! 3s_vs_3z, SMAC's scripted ally policy (attack the closest enemy and stand) never wins, and MAPPO at 200k
//! steps returns what that policy returns (docs/study.md). These hand-written micro policies, which read
//! the simulator's units directly (positions, health, the enemy's current target), play the behaviour a
//! learner must find: kite the zealots with faster, longer-ranged stalkers (3s_vs_3z: 20 of 20 measured);
//! spend shields, not health, against the spine crawler (2s_vs_1sc: 20 of 20); run the marine the zealot
//! chases while the other shoots (2m_vs_1z: 0 of 20, see that test). Each test plays 20 seeded episodes and
//! checks the win rate against a bound with room below what it measured, and that standing and fighting
//! loses on the same seeds, so a change to the combat rules or the enemy AI that makes a map unwinnable, or
//! trivially winnable, fails here. About 1 s in all (test profile).

use glam::Vec2;
use marie::env::smac::{move_towards, SmacConfig, SmacEnv, Unit};
use marie::env::MultiAgentEnv;

const EPISODES: u64 = 20;

/// The move action that leads most directly away from `threat`.
fn away(from: Vec2, threat: Vec2, avail: &[f32]) -> u32 {
    move_towards(
        from,
        from + (from - threat).normalize_or_zero() * 4.0,
        avail,
    )
}

fn hp(u: &Unit) -> f32 {
    u.health + u.shield
}

/// The closest live enemy (index among enemies) and its centre distance.
fn closest_enemy(units: &[Unit], na: usize, from: Vec2) -> Option<(usize, f32)> {
    units[na..]
        .iter()
        .enumerate()
        .filter(|(_, e)| e.alive)
        .map(|(j, e)| (j, (e.pos - from).length()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// Attack `target` (an enemy index) if the action is available, else walk towards it.
fn attack_or_approach(u: &Unit, target: usize, target_pos: Vec2, avail: &[f32]) -> u32 {
    if avail[6 + target] > 0.5 {
        6 + target as u32
    } else {
        move_towards(u.pos, target_pos, avail)
    }
}

/// Plays `EPISODES` episodes of `map` with `policy(env, avail) -> actions`; returns the win rate.
fn win_rate(map: &str, mut policy: impl FnMut(&SmacEnv, &[f32], &mut [bool]) -> Vec<u32>) -> f64 {
    let mut env = SmacEnv::new(map, SmacConfig::default()).unwrap();
    let na = env.spec().n_agents;
    let mut wins = 0;
    for seed in 0..EPISODES {
        let mut obs = env.reset(1000 + seed).unwrap();
        let mut memory = vec![false; na];
        loop {
            let actions = policy(&env, &obs.avail_actions, &mut memory);
            let st = env.step(&actions).unwrap();
            obs = st.observation;
            if st.terminated || st.truncated {
                wins += st.info.won as u32;
                break;
            }
        }
    }
    wins as f64 / EPISODES as f64
}

/// Stand and fight: every agent attacks the closest enemy (the baseline the micro must beat).
fn stand_and_fight(env: &SmacEnv, avail: &[f32], _: &mut [bool]) -> Vec<u32> {
    let (na, n_act) = (env.spec().n_agents, env.spec().n_actions);
    let units = env.units();
    (0..na)
        .map(|a| {
            let (u, av) = (&units[a], &avail[a * n_act..(a + 1) * n_act]);
            match (u.alive, closest_enemy(units, na, u.pos)) {
                (false, _) => 0,
                (true, None) => 1,
                (true, Some((j, _))) => attack_or_approach(u, j, units[na + j].pos, av),
            }
        })
        .collect()
}

/// 3s_vs_3z: stalkers (speed 2.95, range 6) out-run and out-range zealots (2.25, melee). Focus the weakest
/// zealot in reach; a stalker with a zealot closer than `danger` steps away instead of shooting.
fn kite(env: &SmacEnv, avail: &[f32], _: &mut [bool]) -> Vec<u32> {
    let (na, n_act) = (env.spec().n_agents, env.spec().n_actions);
    let units = env.units();
    let focus = units[na..]
        .iter()
        .enumerate()
        .filter(|(_, e)| e.alive)
        .min_by(|a, b| hp(a.1).total_cmp(&hp(b.1)))
        .map(|(j, _)| j);
    (0..na)
        .map(|a| {
            let (u, av) = (&units[a], &avail[a * n_act..(a + 1) * n_act]);
            if !u.alive {
                return 0;
            }
            let Some((near, d)) = closest_enemy(units, na, u.pos) else {
                return 1;
            };
            let danger = 3.0;
            if d < danger {
                return away(u.pos, units[na + near].pos, av);
            }
            let j = focus.filter(|&j| av[6 + j] > 0.5).unwrap_or(near);
            attack_or_approach(u, j, units[na + j].pos, av)
        })
        .collect()
}

/// 2m_vs_1z: a marine is as fast as the zealot (2.25), so the one it chases can stay ahead for as long as it
/// runs a wide circle round the arena (a straight run ends in a wall); the other stands near the middle,
/// in reach of that circle, and shoots, stepping away if the zealot comes close.
fn bait(env: &SmacEnv, avail: &[f32], _: &mut [bool]) -> Vec<u32> {
    let (na, n_act) = (env.spec().n_agents, env.spec().n_actions);
    let units = env.units();
    let zealot = &units[na];
    let centre = Vec2::new(16.0, 16.0);
    (0..na)
        .map(|a| {
            let (u, av) = (&units[a], &avail[a * n_act..(a + 1) * n_act]);
            if !u.alive {
                return 0;
            }
            if !zealot.alive {
                return 1;
            }
            let from_zealot = u.pos - zealot.pos;
            if zealot.auto_target == Some(a as u16) && from_zealot.length() < 6.0 {
                // The move that leaves the most room to the zealot, without leaving the circle of radius 7.5
                // round the centre (the arena is an octagon 20 across).
                let score = |p: Vec2| {
                    (p - zealot.pos).length() - 3.0 * ((p - centre).length() - 7.5).max(0.0)
                };
                let mut best = (f32::NEG_INFINITY, 1u32);
                for (k, dir) in [Vec2::Y, -Vec2::Y, Vec2::X, -Vec2::X].iter().enumerate() {
                    if av[2 + k] > 0.5 && score(u.pos + *dir * 1.1) > best.0 {
                        best = (score(u.pos + *dir * 1.1), 2 + k as u32);
                    }
                }
                return best.1;
            }
            if from_zealot.length() < 2.5 {
                return away(u.pos, zealot.pos, av);
            }
            if av[6] > 0.5 {
                6
            } else {
                move_towards(u.pos, centre.lerp(zealot.pos, 0.5), av)
            }
        })
        .collect()
}

/// 2s_vs_1sc: the spine crawler (range 7, 30 damage per 1.85 s, 300 health) out-ranges the stalkers, and
/// its damage per second against the pair's 320 health and shields is such that standing and shooting
/// leaves it with about 50 health. What wins is spending shields, not health: the stalker it shoots pulls
/// out of range when its shields are gone (the crawler turns on its partner), both wait out of range for
/// the shields to come back (10 s without damage, then 2 per second), and go in again; once the crawler is
/// low enough to die before the stalker it shoots, both stay in (`memory`: withdrawn).
fn swap(env: &SmacEnv, avail: &[f32], withdrawn: &mut [bool]) -> Vec<u32> {
    let (na, n_act) = (env.spec().n_agents, env.spec().n_actions);
    let units = env.units();
    let crawler = &units[na];
    if !crawler.alive {
        return (0..na).map(|a| units[a].alive as u32).collect();
    }
    // Both shoot (about 8.6 damage per second each) while the crawler's target lasts (16.2 per second).
    let shooters = units[..na].iter().filter(|u| u.alive).count() as f32;
    let tank_hp = crawler
        .auto_target
        .map(|t| hp(&units[t as usize]))
        .unwrap_or(f32::INFINITY);
    let all_in = crawler.health < 0.8 * shooters * 8.6 * tank_hp / 16.2;
    let safe = 7.0 + units[0].stats.radius + crawler.stats.radius + 1.5;
    for a in 0..na {
        let u = &units[a];
        if u.alive && u.shield <= 0.0 && !all_in {
            withdrawn[a] = true;
        }
        if u.shield >= u.max_shield || all_in {
            withdrawn[a] = false;
        }
    }
    // Go back in together, once both shields are back: one alone would be the crawler's only target.
    let waiting = (0..na).any(|a| units[a].alive && withdrawn[a]);
    (0..na)
        .map(|a| {
            let (u, av) = (&units[a], &avail[a * n_act..(a + 1) * n_act]);
            if !u.alive {
                return 0;
            }
            if all_in || !waiting || (!withdrawn[a] && av[6] > 0.5) {
                // In together, or still shielded and in reach: the crawler shoots this one meanwhile.
                attack_or_approach(u, 0, crawler.pos, av)
            } else if (crawler.pos - u.pos).length() < safe {
                away(u.pos, crawler.pos, av)
            } else {
                1
            }
        })
        .collect()
}

fn check(map: &str, micro: fn(&SmacEnv, &[f32], &mut [bool]) -> Vec<u32>, at_least: f64) {
    let standing = win_rate(map, stand_and_fight);
    let micro_rate = win_rate(map, micro);
    eprintln!(
        "{map}: stand and fight wins {standing:.2}, micro wins {micro_rate:.2} of {EPISODES}"
    );
    assert!(
        standing <= 0.1,
        "{map}: standing and fighting won {standing:.2}: the map no longer needs micro"
    );
    assert!(
        micro_rate >= at_least,
        "{map}: the micro policy won {micro_rate:.2} < {at_least}"
    );
}

#[test]
fn kiting_wins_3s_vs_3z() {
    check("3s_vs_3z", kite, 0.8);
}

/// Not a win: in this simulator the zealot never lets go of the marine it chases (it switches only to a
/// unit in melee reach), and a marine cannot out-run it, so the bait is run down (0 of 20 measured). SC2's
/// built-in AI is what MAPPO beats on this map in the paper (86.7% at 100k steps); this simulator's is
/// harder. If a change to the enemy AI makes the bait win, this fails: update docs/study.md, whose account
/// of the map rests on it.
#[test]
fn the_zealot_runs_down_a_baiting_marine_on_2m_vs_1z() {
    let standing = win_rate("2m_vs_1z", stand_and_fight);
    let bait_rate = win_rate("2m_vs_1z", bait);
    eprintln!(
        "2m_vs_1z: stand and fight wins {standing:.2}, bait wins {bait_rate:.2} of {EPISODES}"
    );
    assert!(standing <= 0.1, "2m_vs_1z: standing won {standing:.2}");
    assert!(
        bait_rate < 0.25,
        "2m_vs_1z: the bait won {bait_rate:.2}: the map is winnable by micro now; update docs/study.md"
    );
}

#[test]
fn swapping_the_tank_wins_2s_vs_1sc() {
    check("2s_vs_1sc", swap, 0.8);
}
