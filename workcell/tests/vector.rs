//! The workcell as the shared `Env`: a lane of the vector runs exactly the episodes a single
//! workcell runs from the training seeds, with the final observation kept where one ends.

use pnp_common::env::{training_seed, EpisodeEnd};
use pnp_workcell::WorkcellConfig;
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{vec_env, EpisodeStart, PnpEnv, ResetOptions, ACT_DIM};

#[test]
fn a_lane_runs_the_single_workcells_episodes_from_the_training_seeds() {
    let cfg = WorkcellConfig::scenario("worn").unwrap();
    let (k, first) = (2, 5);
    let mut lanes = vec_env(&cfg, k, EpisodeStart::Home, first).unwrap();
    let d = lanes.obs_dim();
    let mut experts: Vec<Expert> = lanes.envs().iter().map(|e| {
        let mut x = Expert::new(ExpertConfig::default());
        x.reset(&e.env);
        x
    }).collect();
    let mut singles: Vec<PnpEnv> = (0..k).map(|_| PnpEnv::new(cfg.clone()).unwrap()).collect();
    let mut want = vec![0f32; d];
    for (j, s) in singles.iter_mut().enumerate() {
        s.reset(training_seed(first, j, 0), ResetOptions::default()).unwrap();
        s.observe(&mut want);
        assert_eq!(&lanes.obs()[j * d..(j + 1) * d], &want[..], "lane {j}'s first observation");
    }
    let mut ended = vec![0u64; k];
    let mut ends = Vec::new();
    while ended.iter().min() < Some(&2) {
        let actions: Vec<f32> = experts.iter_mut().zip(lanes.envs()).flat_map(|(x, e)| x.act(&e.env)).collect();
        let steps = lanes.step(&actions).unwrap();
        for (j, s) in singles.iter_mut().enumerate() {
            let out = s.step(&actions[j * ACT_DIM..(j + 1) * ACT_DIM], &mut want).unwrap();
            assert_eq!((steps[j].reward, steps[j].end, steps[j].info), (out.reward as f32, out.end(), out.info), "lane {j}");
            assert_eq!(&lanes.final_obs()[j * d..(j + 1) * d], &want[..], "lane {j}'s next observation");
            if steps[j].end.is_over() {
                ends.push(steps[j].end);
                ended[j] += 1;
                s.reset(training_seed(first, j, ended[j]), ResetOptions::default()).unwrap();
                s.observe(&mut want);
                experts[j].reset(&lanes.envs()[j].env);
            }
            assert_eq!(&lanes.obs()[j * d..(j + 1) * d], &want[..], "lane {j}'s observation to act on");
        }
    }
    // The expert's episodes end by the seat check (terminated) or at the horizon (truncated).
    assert!(ends.len() >= 4 && ends.iter().all(|e| *e != EpisodeEnd::Continues), "{ends:?}");
}
