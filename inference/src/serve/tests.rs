use super::*;
use crate::client::Client;
use segdoom_codec::{ImageCodec, encode_image};
use segdoom_common::bus::{BusArgs, free_loopback_endpoint};
use segdoom_policy::Policy;

fn sessions() -> (zenoh::Session, zenoh::Session) {
    let ep = free_loopback_endpoint().unwrap();
    let server = zenoh::open(BusArgs::loopback(vec![ep.clone()], vec![]).zenoh_config().unwrap()).wait().unwrap();
    let actor = zenoh::open(BusArgs::loopback(vec![], vec![ep]).zenoh_config().unwrap()).wait().unwrap();
    (server, actor)
}

fn observations(spec: &NetworkSpec, n: usize, t: usize) -> Vec<EnvObs> {
    (0..n)
        .map(|e| {
            if spec.representation == Representation::Vector {
                let vector = (0..spec.obs_dim as usize).map(|k| ((e * 7 + t * 3 + k) as f32 * 0.37).sin()).collect();
                EnvObs { vector, ..EnvObs::default() }
            } else {
                let len = (spec.channels() * spec.height * spec.width) as usize;
                // Masks and frames with runs, as the engine's are.
                let input = (0..len).map(|j| ((j / 13 + e * 5 + t * 11) % 9) as u8 * 3).collect();
                EnvObs { input, ..EnvObs::default() }
            }
        })
        .collect()
}

/// Central and local inference on the same weights give the same
/// actions, log-probs, values and LSTM states, for two actors whose
/// requests share the service's batches; the service answers "behind"
/// until it has the weights the actors hold, and refuses bad requests
/// with why.
#[test]
fn central_inference_equals_local_on_the_same_weights() {
    let specs = [
        NetworkSpec::thesis(Representation::Ss, 1).with_frame(36, 40),
        NetworkSpec::thesis(Representation::RgbSs, 1).with_frame(36, 40),
        NetworkSpec::mlp(4, 3).with_lstm(8),
    ];
    for spec in specs {
        let (server, actor) = sessions();
        let run = RunId::new("central").unwrap();
        let trained = Policy::new(spec.clone(), tch::Device::Cpu, 99).unwrap();
        let weights = trained.to_weights_message("central", 3, 1).unwrap();
        let mut config = ServeConfig::new(run.clone(), spec.clone(), "cpu");
        // Long enough that the two actors' requests, sent in step with
        // each other, meet.
        config.max_wait = Duration::from_millis(30);
        let (stop, shutdown) = Shutdown::new();
        let report = std::thread::scope(|s| {
            let service = s.spawn(|| serve(&server, &config, &shutdown).unwrap());
            let publisher = actor.declare_publisher(keys::weights(&run).unwrap()).wait().unwrap();
            let actors: Vec<_> = (0..2u64)
                .map(|a| {
                    let (actor, spec, weights, run) = (&actor, &spec, &weights, &run);
                    s.spawn(move || {
                        let mut local = Acting::new(PolicyKind::Network, spec, "cpu", 5 + a, false).unwrap();
                        let mut central = Acting::new(PolicyKind::Network, spec, "cpu", 5 + a, false).unwrap();
                        assert_eq!(local.apply("central", weights), Ok(3));
                        assert_eq!(central.apply("central", weights), Ok(3));
                        let client = Client::new(actor, run, &format!("a{a}"), Duration::from_secs(2), 3).unwrap();
                        central.use_central(client);
                        let envs = [0, 1, 2];
                        for t in 0..6 {
                            let obs = observations(spec, 3, t + 10 * a as usize);
                            let refs: Vec<&EnvObs> = obs.iter().collect();
                            let starts = [t == 0, false, t == 3];
                            let got = central.act(&envs, &refs, &starts).unwrap();
                            let want = local.act(&envs, &refs, &starts).unwrap();
                            for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                                let what = format!("{:?} actor {a} step {t} env {k}", spec.representation);
                                assert_eq!((g.action, g.at), (w.action, (1, 3)), "{what}");
                                assert!((g.log_prob - w.log_prob).abs() <= 1e-5, "{what}: {g:?} {w:?}");
                                assert!((g.value - w.value).abs() <= 1e-5 * w.value.abs().max(1.0), "{what}");
                                let (gs, ws) = (central.lstm_state(k), local.lstm_state(k));
                                if let (Some(gs), Some(ws)) = (gs, ws) {
                                    for (x, y) in gs.h.iter().chain(&gs.c).zip(ws.h.iter().chain(&ws.c)) {
                                        assert!((x - y).abs() <= 1e-5, "{what}: LSTM state");
                                    }
                                }
                            }
                        }
                        let obs = observations(spec, 2, 99);
                        let refs: Vec<&EnvObs> = obs.iter().collect();
                        let (g, w) = (central.values(&refs).unwrap(), local.values(&refs).unwrap());
                        assert!(g.iter().zip(&w).all(|(x, y)| (x - y).abs() <= 1e-5 * y.abs().max(1.0)), "{g:?} {w:?}");
                        let (g, w) = (
                            central.values_at(&[1, 2], &refs, &[false, true]).unwrap(),
                            local.values_at(&[1, 2], &refs, &[false, true]).unwrap(),
                        );
                        assert!(g.iter().zip(&w).all(|(x, y)| (x - y).abs() <= 1e-5 * y.abs().max(1.0)), "{g:?} {w:?}");
                    })
                })
                .collect();
            // The service has no weights yet: the actors' first
            // requests hear "behind" and ask again until these arrive.
            std::thread::sleep(Duration::from_millis(700));
            publisher.put(weights.clone()).wait().unwrap();
            let joined: Vec<_> = actors.into_iter().map(|a| a.join()).collect();
            if let Some(Err(panic)) = joined.into_iter().find(Result::is_err) {
                // Stop the service first, so a failed check fails the
                // test instead of hanging it.
                stop.trigger();
                std::panic::resume_unwind(panic);
            }
            // Malformed requests are answered with why.
            let key = keys::act(&run).unwrap();
            let ask = |payload: Vec<u8>| -> ActReply {
                let replies = actor.get(key.clone()).payload(payload).timeout(Duration::from_secs(2)).wait().unwrap();
                let r = replies.recv().unwrap().into_result().unwrap();
                segdoom_proto::decode::<ActReply>(&r.payload().to_bytes()).unwrap()
            };
            assert!(ask(b"\xff\xff garbage".to_vec()).error.starts_with("bad request"));
            let wrong = ActRequest {
                request_id: 7,
                inputs: vec![encode_image(ImageCodec::Lz4, &[0; 12], 3, 4, 1).unwrap()],
                vectors: vec![0.5; 3],
                ..ActRequest::default()
            };
            let r = ask(wrong.encode_to_vec());
            assert!(r.request_id == 7 && r.error.starts_with("bad request"), "{r:?}");
            stop.trigger();
            service.join().unwrap()
        });
        assert_eq!(report.at, (1, 3));
        assert!(report.behind >= 1, "the first requests came before the weights: {report:?}");
        assert_eq!(report.malformed, 2, "{report:?}");
        assert!(report.multi_actor_batches >= 1, "the actors' requests never shared a batch: {report:?}");
        assert!(report.largest_batch >= 6, "{report:?}");
        assert_eq!(report.requests, 2 * (6 + 2), "{report:?}");
    }
}

/// A request for newer weights than the service ever gets fails with
/// a message that says what to do; so does a run with no service.
#[test]
fn no_service_or_one_left_behind_is_a_clear_error() {
    let spec = NetworkSpec::mlp(4, 2);
    let (server, actor) = sessions();
    let run = RunId::new("lonely").unwrap();
    let client = Client::new(&actor, &run, "a", Duration::from_millis(300), 2).unwrap();
    let obs = observations(&spec, 1, 0);
    let refs: Vec<&EnvObs> = obs.iter().collect();
    let err = client.act(&spec, &refs, &[false], None, (0, 0)).unwrap_err().to_string();
    assert!(err.contains("start this run's learner") && err.contains("inference = \"local\""), "{err}");
    let config = ServeConfig::new(run.clone(), spec.clone(), "cpu");
    let (stop, shutdown) = Shutdown::new();
    std::thread::scope(|s| {
        let service = s.spawn(|| serve(&server, &config, &shutdown).unwrap());
        std::thread::sleep(Duration::from_millis(700));
        // Version 0 (the seeded network) is served at once.
        let out = client.act(&spec, &refs, &[false], None, (0, 0));
        let behind = client.act(&spec, &refs, &[false], None, (1, 5));
        stop.trigger();
        let report = service.join().unwrap();
        let out = out.unwrap();
        assert_eq!((out.log_probs.len(), out.values.len(), out.at), (2, 1, (0, 0)));
        let err = behind.unwrap_err().to_string();
        assert!(err.contains(BEHIND) && err.contains("1.5 asked for"), "{err}");
        assert!(report.behind >= 2 && report.requests == 1, "{report:?}");
    });
}
