use super::cnn::Cnn;
use super::inference::{INT8_MAX_BATCH, to_channels_last};
use super::init::{BN_EPS, Seeder};
use super::*;
use crate::spec::conv_out;

#[test]
fn conv_weights_are_orthogonal_rows() {
    let p = Policy::new(NetworkSpec::thesis(Representation::Ss, 1), Device::Cpu, 0).expect("build");
    let w = &p.var_store().variables()["features_extractor.cnn.3.weight"];
    assert_eq!(w.size(), [64, 32, 4, 4]);
    // 64 rows of 512: orthonormal rows scaled by the gain sqrt(2).
    let m = w.view([64, 512]);
    let gram = m.matmul(&m.tr()) / 2.0;
    let eye = Tensor::eye(64, (Kind::Float, Device::Cpu));
    assert!(gram.allclose(&eye, 1e-4, 1e-4, false));
    // Batch norm starts as the identity, as in PyTorch.
    let bn = &p.var_store().variables()["features_extractor.cnn.1.weight"];
    assert!(bn.allclose(&Tensor::ones([32], (Kind::Float, Device::Cpu)), 0., 0., false));
}

#[test]
fn flatten_size_matches_the_thesis() {
    assert_eq!(conv_out(144), Some(14));
    assert_eq!(conv_out(256), Some(28));
    assert_eq!(64 * 14 * 28, 25_088);
    assert_eq!(conv_out(33), Some(1));
    assert_eq!(conv_out(32), None);
}

#[test]
fn shapes_modes_and_determinism() {
    let spec = NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(72, 128);
    let a = Policy::new(spec.clone(), Device::Cpu, 7).expect("build");
    let b = Policy::new(spec, Device::Cpu, 7).expect("build");
    let x = Tensor::rand([3, 4, 72, 128], (Kind::Float, Device::Cpu));
    a.check_input(&x).expect("shape");
    let (oa, ob) = (a.forward_t(&x, false), b.forward_t(&x, false));
    assert_eq!(oa.logits.size(), [3, 18]);
    assert_eq!(oa.values.size(), [3]);
    assert!(oa.logits.allclose(&ob.logits, 0., 0., false), "same seed, same network");
    // Train mode normalises with batch statistics: a different function.
    let t = a.forward_t(&x, true);
    assert!(!t.logits.allclose(&oa.logits, 1e-6, 1e-6, false));
    // The action head starts near uniform (gain 0.01).
    assert!(f64::try_from(oa.logits.abs().max()).expect("scalar") < 0.5);
    let (actions, lp, v) = a.act(&x, true);
    assert_eq!((actions.size(), lp.size(), v.size()), (vec![3], vec![3], vec![3]));
    assert!(a.check_input(&Tensor::zeros([3, 3, 72, 128], (Kind::Float, Device::Cpu))).is_err());
}

#[test]
fn mlp_policy_for_vectors() {
    let p = Policy::new(NetworkSpec::mlp(4, 2), Device::Cpu, 0).expect("build");
    let out = p.forward_t(&Tensor::zeros([5, 4], (Kind::Float, Device::Cpu)), false);
    assert_eq!(out.logits.size(), [5, 2]);
    let names: Vec<String> = p.var_store().variables().into_keys().collect();
    assert!(names.contains(&"mlp_extractor.policy_net.0.weight".to_string()), "{names:?}");
    assert_eq!(names.len(), 12);
}

#[test]
fn bf16_extractor_tracks_f32_and_trains_through_its_copies() {
    let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(72, 128);
    let mut p = Policy::new(spec.clone(), Device::Cpu, 3).expect("build");
    let x = Tensor::rand([8, 1, 72, 128], (Kind::Float, Device::Cpu));
    let f32_out = p.forward_t(&x, true);
    assert!(p.low_precision_copies().is_empty(), "float32 keeps no copies");
    p.set_precision(Precision::Bf16);
    let out = p.forward_t(&x, true);
    assert_eq!(out.logits.kind(), Kind::Float, "heads stay float32");
    // bfloat16 keeps 8 bits of mantissa: close to, but not equal to, f32.
    let diff = f64::try_from((&out.values - &f32_out.values).abs().max()).expect("scalar");
    let scale = f64::try_from(f32_out.values.abs().max()).expect("scalar");
    assert!(diff > 0.0, "the bf16 path must not be the f32 one");
    assert!(diff < 0.05 * scale.max(1e-3), "diff {diff} against values up to {scale}");
    // It computes with bfloat16 copies of its matmul weights: the weights rounded.
    let vars = p.var_store().variables();
    let copies = p.low_precision_copies();
    assert_eq!(copies.len(), 8, "3 convolutions and the feature layer, weight and bias each");
    for (name, c) in copies {
        assert_eq!(c.kind(), Kind::BFloat16, "{name}");
        assert!(c.equal(&vars[name].to_kind(Kind::BFloat16)), "{name} is not its weight rounded");
    }
    // Gradients stop at the copies (bfloat16); the rest are float32.
    let mut params: Vec<(String, Tensor)> = vars.into_iter().filter(|(_, t)| t.requires_grad()).collect();
    params.sort_by(|a, b| a.0.cmp(&b.0));
    let loss = out.values.sum(Kind::Float) + out.logits.sum(Kind::Float);
    let grads = Tensor::run_backward(&[loss], &p.gradient_inputs(&params), false, false);
    for ((name, _), g) in params.iter().zip(&grads) {
        let copied = p.low_precision_copies().iter().any(|(n, _)| n == name);
        assert_eq!(g.kind(), if copied { Kind::BFloat16 } else { Kind::Float }, "{name}");
        assert!(f64::try_from(g.abs().sum(Kind::Float)).expect("scalar") > 0.0, "{name} got no gradient");
    }
    // New weights from outside refresh the copies.
    let before = p.low_precision_copies()[0].1.copy();
    let other = Policy::new(spec, Device::Cpu, 9).expect("build").to_safetensors().expect("bytes");
    p.load_safetensors(&other).expect("load");
    let (name, now) = &p.low_precision_copies()[0];
    assert!(!now.equal(&before), "the copy must follow the loaded weights");
    assert!(now.equal(&p.var_store().variables()[name].to_kind(Kind::BFloat16)));
}

/// The LSTM under sb3-contrib's names, carried across steps: stepping
/// one observation at a time gives what one pass over the sequences
/// gives, an episode start zeroes the state entering it, and the value
/// loss trains neither the LSTM nor the extractor (shared_lstm).
#[test]
fn the_lstm_carries_state_resets_at_episode_starts_and_only_the_actor_trains_it() {
    let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 36).with_lstm(16);
    let p = Policy::new(spec, Device::Cpu, 3).expect("build");
    let vars = p.var_store().variables();
    for (name, dims) in [
        ("lstm_actor.weight_ih_l0", vec![64, 128]),
        ("lstm_actor.weight_hh_l0", vec![64, 16]),
        ("lstm_actor.bias_ih_l0", vec![64]),
        ("lstm_actor.bias_hh_l0", vec![64]),
        ("mlp_extractor.policy_net.0.weight", vec![64, 16]),
    ] {
        assert_eq!(vars[name].size(), dims, "{name}");
    }
    assert!(f64::try_from(vars["lstm_actor.weight_hh_l0"].abs().max()).unwrap() <= 0.25, "U(-1/sqrt(16), ..)");
    let (n_seq, t) = (2i64, 5i64);
    let obs = Tensor::rand([n_seq * t, 1, 36, 36], (Kind::Float, Device::Cpu));
    let state = LstmState {
        h: Tensor::randn([n_seq, 16], (Kind::Float, Device::Cpu)) * 0.3,
        c: Tensor::randn([n_seq, 16], (Kind::Float, Device::Cpu)) * 0.3,
    };
    // Sequence 1 starts an episode at its step 3.
    let mut starts = vec![0f32; (n_seq * t) as usize];
    starts[(t + 3) as usize] = 1.0;
    let starts = Tensor::from_slice(&starts);
    let (whole, last) = tch::no_grad(|| p.forward_seq_t(&obs, n_seq, &state, &starts, false));
    let mut s = state.detach();
    let mut stepped = Vec::new();
    for i in 0..t {
        let rows = Tensor::from_slice(&[i, t + i]);
        let (out, next) = tch::no_grad(|| {
            p.forward_seq_t(&obs.index_select(0, &rows), n_seq, &s, &starts.index_select(0, &rows), false)
        });
        stepped.push(out.logits);
        s = next;
    }
    let stepped = Tensor::stack(&stepped, 1).view([n_seq * t, -1]);
    assert!(whole.logits.allclose(&stepped, 1e-5, 1e-6, false));
    assert!(last.h.allclose(&s.h, 1e-5, 1e-6, false) && last.c.allclose(&s.c, 1e-5, 1e-6, false));
    // From its episode start on, sequence 1 is what a zero state gives.
    let tail = Tensor::from_slice(&[t + 3, t + 4]);
    let fresh = LstmState::zeros(1, 16, Device::Cpu);
    let (restart, _) = tch::no_grad(|| {
        p.forward_seq_t(&obs.index_select(0, &tail), 1, &fresh, &Tensor::from_slice(&[1f32, 0.]), false)
    });
    assert!(whole.logits.index_select(0, &tail).allclose(&restart.logits, 1e-5, 1e-6, false));
    // ...and before it the carried state matters.
    let head = Tensor::from_slice(&[t, t + 1]);
    let (cold, _) = tch::no_grad(|| {
        p.forward_seq_t(&obs.index_select(0, &head), 1, &fresh, &Tensor::from_slice(&[0f32, 0.]), false)
    });
    assert!(!whole.logits.index_select(0, &head).allclose(&cold.logits, 1e-4, 1e-5, false));
    // forward_t is every sample's first step.
    let (first, _) = tch::no_grad(|| {
        p.forward_seq_t(
            &obs,
            n_seq * t,
            &LstmState::zeros(n_seq * t, 16, Device::Cpu),
            &Tensor::zeros([n_seq * t], (Kind::Float, Device::Cpu)),
            false,
        )
    });
    assert!(tch::no_grad(|| p.forward_t(&obs, false)).logits.allclose(&first.logits, 1e-6, 1e-7, false));
    // The value loss reaches the value head only.
    let (out, _) = p.forward_seq_t(&obs, n_seq, &state, &starts, true);
    let names = ["lstm_actor.weight_ih_l0", "features_extractor.linear.0.weight", "value_net.weight"];
    let inputs: Vec<Tensor> = names.iter().map(|n| vars[*n].shallow_clone()).collect();
    let grads = Tensor::run_backward(&[out.values.sum(Kind::Float)], &inputs, false, true);
    // (An input the loss does not reach gets an undefined gradient.)
    let reached = |g: &Tensor| g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0;
    assert!(!reached(&grads[0]), "the value loss trains the LSTM");
    assert!(!reached(&grads[1]), "the value loss trains the extractor");
    assert!(reached(&grads[2]));
}

/// Batch-norm layers (their weight, bias and running statistics) set
/// away from the identity they start as, so folding them is tested.
/// `n` uniform samples in [0, 1) from our own seeded generator: tests
/// run in parallel threads, which share libtorch's global one.
fn uniform(seeder: &mut Seeder, n: usize) -> Tensor {
    Tensor::from_slice(&(0..n).map(|_| seeder.uniform() as f32).collect::<Vec<_>>())
}

fn randomise_batch_norm(p: &Policy) {
    let vars = p.var_store().variables();
    let mut seeder = Seeder(SplitMix64(7));
    tch::no_grad(|| {
        // Sorted: the same names get the same draws in every run.
        let mut names: Vec<&str> = vars.keys().filter_map(|n| n.strip_suffix(".running_mean")).collect();
        names.sort_unstable();
        for name in names {
            let n = vars[&format!("{name}.running_mean")].size()[0] as usize;
            let s = &mut seeder;
            for (var, value) in [
                ("running_mean", Tensor::from_slice(&s.normal(n)) * 0.3),
                ("running_var", uniform(s, n) * 1.5 + 0.2),
                ("weight", uniform(s, n) + 0.5),
                ("bias", Tensor::from_slice(&s.normal(n)) * 0.2),
            ] {
                let mut t = vars[&format!("{name}.{var}")].shallow_clone();
                t.copy_(&value);
            }
        }
    });
}

/// The largest difference of `a` and `b` relative to `b`'s largest value.
fn rel_diff(a: &Tensor, b: &Tensor) -> f64 {
    let d = f64::try_from((a - b).abs().max()).unwrap();
    d / f64::try_from(b.abs().max()).unwrap().max(1e-6)
}

/// The folded network is the eval-mode network: logits (hence the
/// action distribution) and values within float32 rounding, for the
/// thesis representations, channels-last or not, and the MLP policy.
#[test]
fn inference_equals_the_eval_mode_forward_pass() {
    for repr in [Representation::Ss, Representation::RgbSs, Representation::SsStack] {
        let spec = NetworkSpec::thesis(repr, 4).with_frame(72, 128);
        let p = Policy::new(spec.clone(), Device::Cpu, 11).unwrap();
        randomise_batch_norm(&p);
        let x = Tensor::rand([3, i64::from(spec.channels()), 72, 128], (Kind::Float, Device::Cpu));
        let want = tch::no_grad(|| p.forward_t(&x, false));
        for channels_last in [true, false] {
            let got = p.inference_with(channels_last, ActPrecision::Float32).unwrap().forward(&x);
            assert_eq!(got.logits.size(), want.logits.size());
            assert_eq!(got.values.size(), want.values.size());
            let (dl, dv) = (rel_diff(&got.logits, &want.logits), rel_diff(&got.values, &want.values));
            assert!(dl < 1e-4 && dv < 1e-4, "{repr:?} channels_last {channels_last}: logits {dl}, values {dv}");
            let (pg, pw) = (got.logits.softmax(-1, Kind::Float), want.logits.softmax(-1, Kind::Float));
            assert!(f64::try_from((pg - pw).abs().max()).unwrap() < 1e-5, "action probabilities differ");
        }
    }
    let p = Policy::new(NetworkSpec::mlp(4, 3), Device::Cpu, 2).unwrap();
    let x = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
    let (got, want) = (p.inference().unwrap().forward(&x), tch::no_grad(|| p.forward_t(&x, false)));
    assert!(rel_diff(&got.logits, &want.logits) < 1e-5 && rel_diff(&got.values, &want.values) < 1e-5);
}

/// A recurrent network's frozen step is one step of `forward_seq_t`,
/// state and episode starts included.
#[test]
fn inference_steps_the_lstm_as_forward_seq_t() {
    let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 36).with_lstm(16);
    let p = Policy::new(spec, Device::Cpu, 5).unwrap();
    randomise_batch_norm(&p);
    let inf = p.inference().unwrap();
    assert!(inf.is_recurrent());
    let opts = (Kind::Float, Device::Cpu);
    let obs = Tensor::rand([3, 1, 36, 36], opts);
    let state = LstmState { h: Tensor::randn([3, 16], opts) * 0.3, c: Tensor::randn([3, 16], opts) * 0.3 };
    let starts = Tensor::from_slice(&[0f32, 1., 0.]);
    let (want, want_s) = tch::no_grad(|| p.forward_seq_t(&obs, 3, &state, &starts, false));
    let (got, got_s) = inf.step(&obs, &state, &starts);
    assert!(rel_diff(&got.logits, &want.logits) < 1e-4 && rel_diff(&got.values, &want.values) < 1e-4);
    assert!(rel_diff(&got_s.h, &want_s.h) < 1e-4 && rel_diff(&got_s.c, &want_s.c) < 1e-4);
    let zero = tch::no_grad(|| p.forward_t(&obs, false));
    assert!(rel_diff(&inf.forward(&obs).logits, &zero.logits) < 1e-4, "forward starts from the zero state");
}

/// Blocky class masks as a mask observation looks (regions of one
/// class), `n` of them, preprocessed for `spec`.
fn mask_like(spec: &NetworkSpec, n: i64) -> Tensor {
    let c = i64::from(spec.channels());
    let mut seeder = Seeder(SplitMix64(11));
    let coarse = (uniform(&mut seeder, (n * c * 9 * 16) as usize) * 256.0).floor().view([n, c, 9, 16]);
    let full = coarse.upsample_nearest2d([i64::from(spec.height), i64::from(spec.width)], None, None);
    crate::obs::preprocess(spec, &full.to_kind(Kind::Uint8))
}

#[test]
fn int8_acting_keeps_the_action_distribution() {
    // Every input is drawn from seeded generators of our own, so the
    // figures are the same in every run, whatever runs beside it.
    for repr in [Representation::Ss, Representation::RgbSs] {
        let spec = NetworkSpec::thesis(repr, 1);
        let p = Policy::new(spec.clone(), Device::Cpu, 5).unwrap();
        randomise_batch_norm(&p);
        // The seeded action head (gain 0.01) gives uniform actions, on
        // which any precision agrees: scaled to a trained policy's (the
        // thesis runs here reach ~2.6 nats of the 2.89 of 18 actions).
        let vars = p.var_store().variables();
        tch::no_grad(|| {
            let mut w = vars["action_net.weight"].shallow_clone();
            let _ = w.g_mul_scalar_(100.0);
        });
        let x = mask_like(&spec, 200);
        let (f32_net, int8_net) = (p.inference().unwrap(), p.inference_as(ActPrecision::Int8).unwrap());
        // Acting's batches (int8 computes up to INT8_MAX_BATCH at once).
        let parts: Vec<(PolicyOutput, PolicyOutput)> =
            x.split(INT8_MAX_BATCH, 0).iter().map(|p| (f32_net.forward(p), int8_net.forward(p))).collect();
        let cat = |f: fn(&(PolicyOutput, PolicyOutput)) -> &PolicyOutput| PolicyOutput {
            logits: Tensor::cat(&parts.iter().map(|p| f(p).logits.shallow_clone()).collect::<Vec<_>>(), 0),
            values: Tensor::cat(&parts.iter().map(|p| f(p).values.shallow_clone()).collect::<Vec<_>>(), 0),
        };
        let (want, got) = (cat(|p| &p.0), cat(|p| &p.1));
        // A larger batch runs the float32 layer.
        let big = x.narrow(0, 0, INT8_MAX_BATCH + 1);
        assert!(f32_net.forward(&big).logits.equal(&int8_net.forward(&big).logits), "{repr:?}");
        let entropy = f64::try_from(entropy(&want.logits).mean(Kind::Float)).unwrap();
        assert!(entropy < 2.75, "{repr:?}: the reference is as peaked as a trained one ({entropy:.2} nats)");
        let a = agreement(&want, &got).unwrap();
        // Issue 20's KL bound. Its argmax bound (99 %) is checked on real
        // games with trained policies (`segdoom bench actor --rows
        // ss_int8 --policy`, 99.4 % there): these random blocks and
        // weights leave more near-ties between the two likeliest
        // actions, which any rounding flips (97.5 % here).
        assert!(a.mean_kl <= 1e-3 && a.argmax >= 0.95, "{repr:?}: {a:?}");
        assert!(a.mean_kl > 0.0, "{repr:?}: the int8 layer ran ({a:?})");
        assert_eq!(agreement(&want, &want).unwrap().mean_kl, 0.0);
    }
    // A network without a feature layer (SB3's MLP policy) has nothing
    // to quantise: the same outputs.
    let mlp = Policy::new(NetworkSpec::mlp(4, 2), Device::Cpu, 1).unwrap();
    let v = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
    let (a, b) = (mlp.inference().unwrap().forward(&v), mlp.inference_as(ActPrecision::Int8).unwrap().forward(&v));
    assert!(a.logits.equal(&b.logits) && a.values.equal(&b.values));
}

/// The extractor's layers applied to `x` in the layout it comes in
/// (libtorch keeps a channels-last input channels-last throughout).
fn features_in(cnn: &Cnn, x: &Tensor, train: bool) -> Tensor {
    let mut x = x.shallow_clone();
    for ((conv, bn), &s) in cnn.convs.iter().zip(&cnn.strides) {
        x = x.conv2d(&conv.ws, conv.bs.as_ref(), [s, s], [0, 0], [1, 1], 1).apply_t(bn, train).relu();
    }
    x.flatten(1, -1).linear(&cnn.linear.ws, cnn.linear.bs.as_ref()).apply_t(&cnn.bn, train).relu()
}

/// The extractor in float64, NCHW, with leaf copies of the convolution
/// weights to read gradients from: the ground truth for the layouts.
fn f64_features(cnn: &Cnn, x: &Tensor, train: bool) -> (Tensor, Vec<Tensor>) {
    let d = |t: &Tensor| t.detach().to_kind(Kind::Double);
    let bn = |x: &Tensor, bn: &nn::BatchNorm| {
        let (w, b) = (bn.ws.as_ref().map(d), bn.bs.as_ref().map(d));
        let (m, v) = (d(&bn.running_mean), d(&bn.running_var));
        Tensor::batch_norm(x, w.as_ref(), b.as_ref(), Some(&m), Some(&v), train, 0.1, BN_EPS, false)
    };
    let mut x = d(x);
    let mut leaves = Vec::new();
    for ((conv, norm), &s) in cnn.convs.iter().zip(&cnn.strides) {
        let w = d(&conv.ws).set_requires_grad(true);
        x = bn(&x.conv2d(&w, conv.bs.as_ref().map(d).as_ref(), [s, s], [0, 0], [1, 1], 1), norm).relu();
        leaves.push(w);
    }
    let x = x.flatten(1, -1).linear(&d(&cnn.linear.ws), cnn.linear.bs.as_ref().map(d).as_ref());
    (bn(&x, &cnn.bn).relu(), leaves)
}

#[test]
fn channels_last_has_nhwc_strides_whatever_the_channels() {
    for [n, c, h, w] in [[2i64, 1, 5, 7], [2, 4, 5, 7], [1, 3, 6, 4], [1, 1, 3, 3]] {
        let t = Tensor::arange(n * c * h * w, (Kind::Float, Device::Cpu)).view([n, c, h, w]);
        let cl = to_channels_last(&t);
        assert!(cl.equal(&t), "{:?}: values moved", t.size());
        assert_eq!(cl.stride(), [h * w * c, 1, w * c, c], "{:?}", t.size());
        // What the strides are for: libtorch runs the convolution
        // channels-last (its output says so), one channel or not. With
        // one channel, permuting and back kept NCHW strides here.
        let k = Tensor::ones([8, c, 2, 2], (Kind::Float, Device::Cpu));
        let out = cl.conv2d(&k, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1);
        assert_eq!(out.stride()[1], 1, "{:?}: the convolution ran NCHW", t.size());
        assert!(out.allclose(&t.conv2d(&k, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1), 1e-5, 1e-5, false));
    }
    // Anything but 4-d passes through.
    let v = Tensor::ones([3, 4], (Kind::Float, Device::Cpu));
    assert_eq!(to_channels_last(&v).stride(), v.stride());
}

/// Why the update stays NCHW: its forward and backward at the thesis
/// batch in both layouts, time and the convolution gradients' distance to
/// float64's: `cargo test --release -p segdoom-policy --lib
/// profile_update_layouts -- --ignored --nocapture`.
#[test]
#[ignore = "a timing profile, not a check"]
fn profile_update_layouts() {
    for repr in [Representation::Ss, Representation::RgbSs] {
        let spec = NetworkSpec::thesis(repr, 1);
        let p = Policy::new(spec.clone(), Device::Cpu, 1).unwrap();
        let cnn = p.cnn.as_ref().unwrap();
        let shape = [32, i64::from(spec.channels()), i64::from(spec.height), i64::from(spec.width)];
        let x = Tensor::rand(shape, (Kind::Float, Device::Cpu));
        let weights: Vec<Tensor> = cnn.convs.iter().map(|(c, _)| c.ws.shallow_clone()).collect();
        let gradients = |f: &dyn Fn() -> Tensor| {
            for w in &weights {
                let mut g = w.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
            }
            let out = f();
            (&out * &out).sum(Kind::Float).backward();
            weights.iter().map(|w| w.grad().copy()).collect::<Vec<_>>()
        };
        let (out, leaves) = f64_features(cnn, &x, true);
        (&out * &out).sum(Kind::Double).backward();
        let exact: Vec<Tensor> = leaves.iter().map(|l| l.grad().to_kind(Kind::Float)).collect();
        let error = |g: Vec<Tensor>| g.iter().zip(&exact).map(|(g, e)| rel_diff(g, e)).fold(0.0, f64::max);
        for threads in [1, 2] {
            tch::set_num_threads(threads);
            let nchw = || features_in(cnn, &x, true);
            let cl = || features_in(cnn, &to_channels_last(&x), true);
            let (en, ec) = (error(gradients(&nchw)), error(gradients(&cl)));
            let step = |f: &dyn Fn() -> Tensor| time_ms(|| f().sum(Kind::Float).backward());
            let (tn, tc) = (step(&nchw), step(&cl));
            println!(
                "{repr:?}, threads {threads}, batch 32, extractor forward+backward: NCHW {tn:.1} ms, \
                 channels-last {tc:.1} ms ({:.2}x); convolution gradients from float64's: NCHW {en:.1e}, \
                 channels-last {ec:.1e}",
                tn / tc
            );
        }
    }
}

/// Milliseconds per call of `f`, the median of 7 rounds of 20 calls.
fn time_ms(mut f: impl FnMut()) -> f64 {
    for _ in 0..10 {
        f();
    }
    let mut rounds: Vec<f64> = (0..7)
        .map(|_| {
            let t = std::time::Instant::now();
            for _ in 0..20 {
                f();
            }
            t.elapsed().as_secs_f64() * 1e3 / 20.0
        })
        .collect();
    rounds.sort_by(f64::total_cmp);
    rounds[3]
}

/// The profile of acting's forward pass at the thesis frame, batch 2
/// (two envs), for the variants: `cargo test --release -p
/// segdoom-policy --lib profile_inference -- --ignored --nocapture`.
#[test]
#[ignore = "a timing profile, not a check"]
fn profile_inference() {
    let opts = (Kind::Float, Device::Cpu);
    let n = 1024;
    let (a, b) = (Tensor::rand([n, n], opts), Tensor::rand([n, n], opts));
    for threads in [1, 2] {
        tch::set_num_threads(threads);
        let ms = time_ms(|| {
            let _ = a.matmul(&b);
        });
        println!("threads {threads}: {n}^3 matmul {ms:.2} ms = {:.1} GFLOP/s", 2.0 * (n as f64).powi(3) / ms / 1e6);
    }
    // What the engine's frames do to the caches between two actions.
    let mut evict = Tensor::zeros([16 << 20], opts);
    for repr in [Representation::Ss, Representation::RgbSs] {
        let spec = NetworkSpec::thesis(repr, 1);
        let p = Policy::new(spec.clone(), Device::Cpu, 1).unwrap();
        randomise_batch_norm(&p);
        let x = Tensor::rand([2, i64::from(spec.channels()), 144, 256], opts);
        let (nchw, cl) = (
            p.inference_with(false, ActPrecision::Float32).unwrap(),
            p.inference_with(true, ActPrecision::Float32).unwrap(),
        );
        println!("{repr:?}: {:.1} MFLOP a sample", forward_flops(&spec) / 1e6);
        for threads in [1, 2] {
            tch::set_num_threads(threads);
            // Layer by layer, channels-last.
            let mut h = to_channels_last(&x);
            let mut layers = Vec::new();
            for (w, b, s) in &cl.convs {
                let conv = |h: &Tensor| h.conv2d(w, Some(b), [*s, *s], [0, 0], [1, 1], 1).relu();
                layers.push(format!("{:.3}", time_ms(|| drop(conv(&h)))));
                h = conv(&h);
            }
            // The same convolutions as one im2col and one matmul each (NCHW).
            let mut h2 = x.shallow_clone();
            let mut unfolded = Vec::new();
            for (w, b, s) in &nchw.convs {
                let k = w.size()[2];
                let conv = |h: &Tensor| {
                    let (hh, ww) = (h.size()[2], h.size()[3]);
                    let cols = h.im2col([k, k], [1, 1], [0, 0], [*s, *s]);
                    let out = w.view([w.size()[0], -1]).matmul(&cols) + b.view([1, -1, 1]);
                    out.view([h.size()[0], w.size()[0], (hh - k) / s + 1, (ww - k) / s + 1]).relu()
                };
                unfolded.push(format!("{:.3}", time_ms(|| drop(conv(&h2)))));
                h2 = conv(&h2);
            }
            println!("  threads {threads}: im2col convolutions {} ms", unfolded.join(" "));
            let flat = h.contiguous().flatten(1, -1);
            let (w, b) = cl.feature.as_ref().unwrap();
            layers.push(format!("{:.3}", time_ms(|| drop(flat.linear(w, Some(b)).relu()))));
            let mut cold = Vec::new();
            for _ in 0..20 {
                let _ = evict.fill_(1.0);
                let t = std::time::Instant::now();
                let _ = flat.linear(w, Some(b)).relu();
                cold.push(t.elapsed().as_secs_f64() * 1e3);
            }
            cold.sort_by(f64::total_cmp);
            let f = flat.linear(w, Some(b)).relu();
            layers.push(format!("{:.3}", time_ms(|| drop(cl.heads(&f)))));
            let eval = time_ms(|| drop(tch::no_grad(|| p.forward_t(&x, false))));
            let folded = time_ms(|| drop(nchw.forward(&x)));
            let last = time_ms(|| drop(cl.forward(&x)));
            println!(
                "  threads {threads}, batch 2: forward_t {eval:.3} ms, folded NCHW {folded:.3} ms, folded \
                 channels-last {last:.3} ms; its layers (conv 1-3, feature, heads) {} ms; feature layer after \
                 evicting the caches {:.3} ms",
                layers.join(" "),
                cold[10]
            );
        }
    }
}

#[test]
fn flop_count_of_the_thesis_network() {
    let ss = forward_flops(&NetworkSpec::thesis(Representation::Ss, 1));
    let convs = 2.0 * (35.0 * 63.0 * 32.0 * 25.0 + 16.0 * 30.0 * 64.0 * 512.0 + 14.0 * 28.0 * 64.0 * 576.0);
    let heads = 2.0 * (2.0 * (128.0 * 64.0 + 64.0 * 64.0) + 64.0 * 19.0);
    assert_eq!(ss, convs + 2.0 * 25_088.0 * 128.0 + heads);
    assert!((ss / 1e6 - 70.3).abs() < 0.1, "{ss}");
    let rgb_ss = forward_flops(&NetworkSpec::thesis(Representation::RgbSs, 1));
    assert_eq!(rgb_ss - ss, 2.0 * 35.0 * 63.0 * 32.0 * 25.0 * 3.0, "three more input channels");
}
