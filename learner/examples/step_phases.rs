//! Times the phases of one PPO gradient step on the thesis network (forward
//! with the losses, backward, gradient clipping, Adam) in float32 and in
//! bfloat16, on a random batch: where an update's time goes, without the
//! buffer, the bus or SB3 around it.
//!
//! ```text
//! cargo run --release -p segdoom-learner --example step_phases -- [ss|rgb-ss] [--iters N] [--only f32|bf16] [--default-malloc]
//! ```
//! `--default-malloc` leaves glibc's mmap threshold as it is (what
//! `segdoom_common::alloc` changes), to see what it costs.

use std::time::Instant;

use segdoom_learner::ppo::{Minibatch, PpoConfig, losses, trainable};
use segdoom_policy::{NetworkSpec, Policy, Precision, Representation};
use segdoom_torchkit::adam::{Adam, grad_norm_scale};
use tch::{Device, Kind, Tensor};

const WARMUP: usize = 3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1));
    let representation = if args.iter().any(|a| a == "rgb-ss") { Representation::RgbSs } else { Representation::Ss };
    let iters: usize = flag("--iters").map(|v| v.parse()).transpose()?.unwrap_or(20).max(1);
    if !args.iter().any(|a| a == "--default-malloc") {
        let _ = segdoom_common::alloc::keep_large_allocations();
    }
    let spec = NetworkSpec::thesis(representation, 1);
    let (c, h, w) = (i64::from(spec.channels()), i64::from(spec.height), i64::from(spec.width));
    let n = 32;
    println!("{representation:?}, batch {n}, {} torch threads, ms per step (mean of {iters})", tch::get_num_threads());
    for precision in [Precision::F32, Precision::Bf16] {
        let name = if precision == Precision::F32 { "f32" } else { "bf16" };
        if flag("--only").is_some_and(|o| o != name) {
            continue;
        }
        let mut policy = Policy::new(spec.clone(), Device::Cpu, 0)?;
        policy.set_precision(precision);
        let params = trainable(&policy);
        let mut adam = Adam::new(1e-3);
        let cpu = (Kind::Float, Device::Cpu);
        let mb = Minibatch {
            obs: Tensor::rand([n, c, h, w], cpu).to_kind(policy.input_kind()),
            actions: Tensor::randint(i64::from(spec.num_actions), [n], (Kind::Int64, Device::Cpu)),
            old_log_prob: Tensor::full([n], -(f64::from(spec.num_actions).ln()), cpu),
            old_values: Tensor::zeros([n], cpu),
            advantages: Tensor::randn([n], cpu),
            returns: Tensor::randn([n], cpu),
        };
        let config = PpoConfig::default();
        let inputs = policy.gradient_inputs(&params);
        // forward + losses, backward, clip, adam (as ppo::step runs them)
        let mut total = [0f64; 4];
        for i in 0..WARMUP + iters {
            let mut t = [0f64; 4];
            let s = Instant::now();
            let (loss, _) = losses(&policy, &mb, &config, config.clip_range);
            t[0] = s.elapsed().as_secs_f64();
            let s = Instant::now();
            let grads = Tensor::f_run_backward(&[&loss], &inputs, false, false)?;
            t[1] = s.elapsed().as_secs_f64();
            let s = Instant::now();
            let (_, scale) = grad_norm_scale(&grads, config.max_grad_norm);
            t[2] = s.elapsed().as_secs_f64();
            let s = Instant::now();
            adam.step_with(&params, &grads, scale, policy.low_precision_copies());
            t[3] = s.elapsed().as_secs_f64();
            if i >= WARMUP {
                total.iter_mut().zip(t).for_each(|(a, b)| *a += b);
            }
        }
        let ms = total.map(|v| v / iters as f64 * 1e3);
        println!(
            "{name:>5}: forward+losses {:5.1} | backward {:5.1} | clip {:4.1} | adam {:4.1} | step {:5.1}",
            ms[0],
            ms[1],
            ms[2],
            ms[3],
            ms.iter().sum::<f64>()
        );
    }
    Ok(())
}
