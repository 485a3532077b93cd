//! Net files and the nets' basic contracts.

use tch::{nn, Device, Kind, Tensor};

use super::*;
use crate::ObsLayout;

fn layout() -> ObsLayout {
    ObsLayout::new("thesis", &["ee_x", "ee_y", "ee_z", "stage"])
}

fn reward_net(seed: u64) -> (nn::VarStore, RewardNet) {
    let vs = nn::VarStore::new(Device::Cpu);
    let net = RewardNet::new(&(vs.root() / "reward"), RewardNetArch::shaped_state_only(4, 2, 0.99), &mut InitRng::seed_from_u64(seed));
    (vs, net)
}

#[test]
fn net_file_round_trip() {
    let (vs, net) = reward_net(1);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pick.net");
    save_net(&path, "reward", &net.arch, &layout(), &vs).unwrap();
    let (mut vs2, net2) = reward_net(2);
    let obs = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
    let acts = Tensor::zeros([5, 2], (Kind::Float, Device::Cpu));
    assert!(!net.g(&obs, &acts).allclose(&net2.g(&obs, &acts), 1e-6, 1e-6, false));
    let header = load_net(&path, "reward", &net2.arch, &layout(), &mut vs2).unwrap();
    assert_eq!(header.layout_hash, layout().hash());
    assert_eq!(header.version, NET_FILE_VERSION);
    assert!(net.g(&obs, &acts).equal(&net2.g(&obs, &acts)));
}

#[test]
fn net_file_refuses_mismatches_and_names_them() {
    let (vs, net) = reward_net(1);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pick.net");
    save_net(&path, "reward", &net.arch, &layout(), &vs).unwrap();
    let (mut vs2, _) = reward_net(2);

    let other = ObsLayout::new("contact", &["ee_x", "ee_y", "ee_z", "f_n"]);
    let err = load_net(&path, "reward", &net.arch, &other, &mut vs2).unwrap_err().to_string();
    assert!(err.contains("`contact`") && err.contains("`thesis`") && err.contains("reward net"), "{err}");

    let mut arch = net.arch.clone();
    arch.reward_hidden = vec![64];
    let err = load_net(&path, "reward", &arch, &layout(), &mut vs2).unwrap_err().to_string();
    assert!(err.contains("architecture mismatch") && err.contains("64"), "{err}");

    let err = load_net(&path, "gaussian_policy", &net.arch, &layout(), &mut vs2).unwrap_err().to_string();
    assert!(err.contains("holds a `reward` net"), "{err}");

    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 1] ^= 1;
    std::fs::write(&path, bytes).unwrap();
    let err = load_net(&path, "reward", &net.arch, &layout(), &mut vs2).unwrap_err().to_string();
    assert!(err.contains("checksum"), "{err}");
}

#[test]
fn policy_log_prob_and_entropy_are_gaussian() {
    let vs = nn::VarStore::new(Device::Cpu);
    let arch = ActorCriticArch::thesis(3, 2);
    let pi = GaussianPolicy::new(&(vs.root() / "pi"), &arch, &mut InitRng::seed_from_u64(0));
    let obs = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
    let mean = pi.mean(&obs);
    // At the mean, log N = -d/2 ln(2 pi) - sum(log_std), log_std = 0 at init.
    let (lp, ent) = pi.evaluate_actions(&obs, &mean);
    let want = -(2.0 * std::f64::consts::PI).ln();
    assert!((lp.double_value(&[0]) - want).abs() < 1e-5);
    assert!((ent.double_value(&[0]) - (1.0 + (2.0 * std::f64::consts::PI).ln())).abs() < 1e-5);
    assert_eq!(pi.latent.arch.hidden, vec![256, 256]);
}

#[test]
fn same_seed_same_weights() {
    let (vs1, _) = reward_net(7);
    let (vs2, _) = reward_net(7);
    for (k, v) in vs1.variables() {
        assert!(v.equal(&vs2.variables()[&k]), "{k}");
    }
}

#[test]
fn orthogonal_init_is_orthogonal() {
    let vs = nn::VarStore::new(Device::Cpu);
    let l = mlp::linear(vs.root() / "l", 8, 5, WeightInit::Orthogonal { gain: 2.0 }, &mut InitRng::seed_from_u64(3));
    let wwt = l.ws.matmul(&l.ws.tr());
    assert!(wwt.allclose(&(Tensor::eye(5, (Kind::Float, Device::Cpu)) * 4.0), 1e-4, 1e-4, false));
}
