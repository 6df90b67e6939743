//! `docker compose up` against real containers: the image deploy/build-image
//! builds, the top-level docker-compose.yml on the cartpole preset, a router,
//! the learner and two actors, then a third actor by `--scale actor=3`.
//!
//! Docker is not preinstalled where CI runs: as root this test installs
//! Debian's docker.io, docker-compose and debootstrap when they are missing,
//! starts dockerd when no daemon answers (and stops the one it started), and
//! leaves the image and the layer cache for the next run. Containers talk
//! only on the compose project's own network; the project name is unique to
//! this process, and `down -v` removes its containers, network and volumes
//! however the test ends. `SEGDOOM_SKIP_COMPOSE=1` skips it, saying so; so
//! does a machine where it cannot work (not root and no docker), loudly.
//! deploy/test-cluster runs the longer checks (faults, resume, recording).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr, clippy::print_stdout)]

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().unwrap()
}

/// Runs `cmd` to its end or `limit`, whichever is first (killed then);
/// `None` on a timeout. Output is read while it runs, so a chatty command
/// cannot block on a full pipe.
fn run_for(cmd: &mut Command, limit: Duration) -> Option<Output> {
    let mut child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let (mut out, mut err) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let o = std::thread::spawn(move || {
        let mut b = Vec::new();
        let _ = out.read_to_end(&mut b);
        b
    });
    let e = std::thread::spawn(move || {
        let mut b = Vec::new();
        let _ = err.read_to_end(&mut b);
        b
    });
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let (stdout, stderr) = (o.join().unwrap(), e.join().unwrap());
    status.map(|status| Output { status, stdout, stderr })
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn found(program: &str) -> bool {
    Command::new("sh").args(["-c", &format!("command -v {program}")]).output().is_ok_and(|o| o.status.success())
}

fn is_root() -> bool {
    Command::new("id").arg("-u").output().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

fn daemon_answers() -> bool {
    run_for(Command::new("docker").arg("info"), Duration::from_secs(20)).is_some_and(|o| o.status.success())
}

/// dockerd, when this test had to start it: stopped (SIGTERM, then waited
/// for) when the test ends, so nothing of ours keeps running.
struct Daemon(Option<Child>);

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(mut d) = self.0.take() {
            let _ = Command::new("kill").args(["-TERM", &d.id().to_string()]).status();
            let deadline = Instant::now() + Duration::from_secs(30);
            while Instant::now() < deadline && matches!(d.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(200));
            }
            let _ = d.kill();
            let _ = d.wait();
            eprintln!("compose: stopped the dockerd this test started");
        }
    }
}

/// Docker, the Compose v1 client and debootstrap, installed and started
/// where missing; `Err(why)` where that cannot be done here.
fn docker(logs: &Path) -> Result<Daemon, String> {
    let missing: Vec<&str> = [("docker", "docker.io"), ("dockerd", "docker.io"), ("docker-compose", "docker-compose")]
        .into_iter()
        .chain([("debootstrap", "debootstrap")])
        .filter(|(p, _)| !found(p))
        .map(|(_, pkg)| pkg)
        .collect();
    if !missing.is_empty() {
        if !is_root() || !found("apt-get") {
            return Err(format!("{missing:?} missing, and installing them needs root and apt-get"));
        }
        let mut pkgs = missing.clone();
        pkgs.dedup();
        eprintln!("compose: installing {pkgs:?} from Debian's packages");
        let t = Instant::now();
        let script = format!(
            "apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends {}",
            pkgs.join(" ")
        );
        let out = run_for(Command::new("sh").args(["-c", &script]), Duration::from_secs(600))
            .ok_or("apt-get install ran past 10 minutes")?;
        if !out.status.success() {
            return Err(format!("apt-get install {pkgs:?} failed:\n{}", text(&out)));
        }
        eprintln!("compose: installed in {:.0} s", t.elapsed().as_secs_f64());
    }
    if daemon_answers() {
        return Ok(Daemon(None));
    }
    if !is_root() {
        return Err("no docker daemon answers, and starting dockerd needs root".into());
    }
    eprintln!("compose: no docker daemon answers; starting dockerd (log: {})", logs.join("dockerd.log").display());
    let log = std::fs::File::create(logs.join("dockerd.log")).unwrap();
    let child = Command::new("dockerd")
        .stdin(Stdio::null())
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .map_err(|e| format!("cannot start dockerd: {e}"))?;
    let daemon = Daemon(Some(child));
    let deadline = Instant::now() + Duration::from_secs(60);
    while !daemon_answers() {
        if Instant::now() > deadline {
            let log = std::fs::read_to_string(logs.join("dockerd.log")).unwrap_or_default();
            panic!("dockerd did not answer within 60 s:\n{log}");
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    Ok(daemon)
}

/// One compose project: `docker-compose -p NAME ...` in the checkout, and
/// `down -v` when dropped (passed or panicked).
struct Project {
    name: String,
    env: Vec<(String, String)>,
    config_dir: PathBuf,
}

impl Project {
    fn compose(&self, args: &[&str]) -> Command {
        let mut c = Command::new("docker-compose");
        c.current_dir(root()).args(["--ansi", "never"]).args(["-p", &self.name]).args(args);
        c.envs(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        c
    }

    /// `docker-compose ARGS`, which must succeed within `limit`.
    fn ok(&self, args: &[&str], limit: Duration) -> Output {
        let out = run_for(&mut self.compose(args), limit)
            .unwrap_or_else(|| self.fail(&format!("docker-compose {} ran past {limit:?}", args.join(" "))));
        if !out.status.success() {
            self.fail(&format!("docker-compose {} failed: {}", args.join(" "), text(&out)));
        }
        out
    }

    /// Panics with `why` and every container's last log lines.
    fn fail(&self, why: &str) -> ! {
        let logs = run_for(&mut self.compose(&["logs", "--no-color", "--tail", "40"]), Duration::from_secs(60))
            .map_or("(docker-compose logs timed out)".into(), |o| text(&o));
        let ps = run_for(&mut self.compose(&["ps"]), Duration::from_secs(30)).map_or(String::new(), |o| text(&o));
        panic!("{why}\n--- containers:\n{ps}\n--- their logs:\n{logs}");
    }

    /// `segdoom status --json` of the run, from a container on the
    /// project's network (what a user's `docker compose run status` does).
    fn status(&self) -> Option<serde_json::Value> {
        let out = run_for(
            &mut self.compose(&["run", "--rm", "-T", "status", "status", "--json", "--timeout", "10"]),
            Duration::from_secs(60),
        )?;
        if !out.status.success() {
            eprintln!("compose: status: {}", String::from_utf8_lossy(&out.stderr).trim());
            return None;
        }
        serde_json::from_slice(&out.stdout).ok()
    }

    /// The learner's metrics.csv rows: `(total_timesteps, iterations)`.
    fn metrics(&self) -> Vec<(u64, u64)> {
        let out = run_for(
            &mut self.compose(&["exec", "-T", "learner", "sh", "-c", "cat /segdoom/runs/*/metrics.csv"]),
            Duration::from_secs(30),
        );
        let Some(out) = out.filter(|o| o.status.success()) else { return Vec::new() };
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .skip(1)
            .filter_map(|l| {
                let mut f = l.split(',');
                let steps = f.next()?.parse().ok()?;
                let iterations = f.nth(1)?.parse().ok()?;
                Some((steps, iterations))
            })
            .collect()
    }
}

impl Drop for Project {
    fn drop(&mut self) {
        let down = run_for(
            &mut self.compose(&["--profile", "tools", "down", "-v", "--remove-orphans", "-t", "10"]),
            Duration::from_secs(120),
        );
        match down {
            Some(o) if o.status.success() => eprintln!("compose: project {} removed (down -v)", self.name),
            Some(o) => eprintln!("compose: down -v of {} failed: {}", self.name, text(&o)),
            None => eprintln!("compose: down -v of {} ran past 120 s", self.name),
        }
        let _ = std::fs::remove_dir_all(&self.config_dir);
    }
}

/// `(kind, id, stats)` of a status document.
fn roles(doc: &serde_json::Value) -> Vec<(String, String, serde_json::Value)> {
    doc["roles"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|r| {
                    let s = |k: &str| r[k].as_str().unwrap_or_default().to_string();
                    (s("kind"), s("id"), r["stats"].clone())
                })
                .collect()
        })
        .unwrap_or_default()
}

fn stat(stats: &serde_json::Value, key: &str) -> f64 {
    stats[key].as_f64().unwrap_or(0.0)
}

#[test]
fn docker_compose_trains_cartpole_and_scales_actors() {
    if std::env::var_os("SEGDOOM_SKIP_COMPOSE").is_some() {
        eprintln!("\n*** compose: SKIPPED: SEGDOOM_SKIP_COMPOSE is set ***\n");
        return;
    }
    let started = Instant::now();
    let logs = std::env::temp_dir().join(format!("segdoom-compose-{}", std::process::id()));
    std::fs::create_dir_all(&logs).unwrap();
    let _daemon = match docker(&logs) {
        Ok(d) => d,
        // Root on Debian (CI) can always get docker: there, failing to is a
        // failure, not a reason to skip.
        Err(why) if !is_root() => {
            eprintln!("\n*** compose: SKIPPED, cannot work here: {why} ***\n");
            return;
        }
        Err(why) => panic!("docker is not usable: {why}"),
    };
    eprintln!("compose: docker ready after {:.0} s", started.elapsed().as_secs_f64());

    // The image, from this test's own binary (the tests' build is the one
    // that is current; building another could rebuild the workspace).
    let t = Instant::now();
    let build = run_for(
        Command::new(root().join("deploy/build-image"))
            .current_dir(root())
            .env("SEGDOOM_BINARY", env!("CARGO_BIN_EXE_segdoom")),
        Duration::from_secs(900),
    )
    .expect("deploy/build-image ran past 15 minutes");
    assert!(build.status.success(), "deploy/build-image failed:\n{}", text(&build));
    // What it did (base made or reused, runtime built or reused): cold and
    // warm builds read differently in CI's log.
    for line in String::from_utf8_lossy(&build.stderr).lines().filter(|l| l.starts_with("build-image:")) {
        eprintln!("compose: {line}");
    }
    let image = String::from_utf8_lossy(&build.stdout).lines().last().unwrap_or_default().trim().to_string();
    assert!(image.starts_with("segdoom:"), "deploy/build-image printed no image tag:\n{}", text(&build));
    eprintln!("compose: built {image} in {:.0} s", t.elapsed().as_secs_f64());

    // The cartpole preset, with actor stats twice a second (to watch the
    // third actor's rollouts) and steps enough to outlast the test. Under
    // runs/ (ignored by git) so the containers see it in the mounted project.
    let name = format!("sdcompose{}", std::process::id());
    let config_dir = root().join("runs").join(&name);
    std::fs::create_dir_all(&config_dir).unwrap();
    let preset = std::fs::read_to_string(root().join("configs/cartpole.toml")).unwrap();
    let body = preset
        .replace("[actor]\n", "[actor]\nstats_interval_s = 0.5\n")
        .replace("total_steps = 200000", "total_steps = 100000000");
    assert!(body.contains("stats_interval_s = 0.5") && body.contains("total_steps = 100000000"), "{body}");
    std::fs::write(config_dir.join("run.toml"), body).unwrap();
    let env = [
        ("SEGDOOM_IMAGE", image.as_str()),
        ("SEGDOOM_RUN_CONFIG", &format!("runs/{name}/run.toml")),
        ("SEGDOOM_RUN", "compose"),
        // Healthchecks often, so dependants start within seconds.
        ("SEGDOOM_HEALTH_INTERVAL", "2s"),
    ];
    let project = Project {
        name: name.clone(),
        env: env.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
        config_dir,
    };

    // Up: a router, the learner and deploy.replicas = 2 actors.
    let t = Instant::now();
    project.ok(&["up", "-d"], Duration::from_secs(180));
    eprintln!("compose: up -d in {:.0} s", t.elapsed().as_secs_f64());
    let deadline = Instant::now() + Duration::from_secs(180);
    let doc = loop {
        if let Some(doc) = project.status() {
            let rs = roles(&doc);
            let updates = rs.iter().find(|r| r.0 == "learner").map_or(0.0, |r| stat(&r.2, "updates"));
            if updates >= 20.0 {
                break doc;
            }
        }
        if Instant::now() > deadline {
            project.fail("the learner did not reach 20 updates within 180 s of `up`");
        }
        std::thread::sleep(Duration::from_secs(1));
    };
    println!("{}", serde_json::to_string_pretty(&doc).unwrap());
    let rs = roles(&doc);
    let first: Vec<String> = rs.iter().filter(|r| r.0 == "actor").map(|r| r.1.clone()).collect();
    if first.len() != 2 {
        project.fail(&format!("status from a container lists {} actors, not 2: {rs:?}", first.len()));
    }
    eprintln!("compose: 20 updates with 2 actors {:.0} s after up", t.elapsed().as_secs_f64());

    // Logs suit a cluster: no colour codes (stderr is no terminal there).
    let learner_log = project.ok(&["logs", "--no-color", "learner"], Duration::from_secs(60));
    let learner_log = text(&learner_log);
    assert!(learner_log.contains("learner starting"), "{learner_log}");
    assert!(!learner_log.contains('\u{1b}'), "the learner's log holds ANSI escapes:\n{learner_log}");

    // A third actor: it comes up, and the learner trains on its rollouts.
    // Each cartpole rollout of an actor is 8 envs x 32 steps, so the steps
    // an update adds beyond two actors' are the third's. Every
    // rollout it publishes is trained on, dropped (counted by the learner:
    // e.g. acted with weights older than sync mode takes) or still on its
    // way: at most 2 may be dropped, and at every look all but a few of its
    // published rollouts are accounted for (its stats are up to 0.5 s old;
    // one rollout is in flight).
    let before = project.metrics();
    let per_update: Vec<u64> = before.windows(2).map(|w| w[1].0 - w[0].0).collect();
    let two = *per_update.last().unwrap_or_else(|| project.fail("the learner's metrics.csv has no rows"));
    assert!(per_update.iter().rev().take(5).all(|d| *d == two), "updates of two actors differ in size: {per_update:?}");
    let per_actor = two / 2;
    let learner_stat = |doc: &serde_json::Value, key: &str| {
        roles(doc).iter().find(|r| r.0 == "learner").map_or(0.0, |r| stat(&r.2, key)) as u64
    };
    let dropped_before =
        learner_stat(&project.status().unwrap_or_else(|| project.fail("status failed")), "dropped_samples");
    let t = Instant::now();
    project.ok(&["up", "-d", "--scale", "actor=3"], Duration::from_secs(120));
    let deadline = Instant::now() + Duration::from_secs(90);
    let mut looks = 0;
    let (chunks, trained, dropped) = loop {
        let doc = project.status();
        let rows = project.metrics();
        let third = doc.as_ref().and_then(|d| {
            roles(d).into_iter().filter(|r| r.0 == "actor" && !first.contains(&r.1)).map(|r| stat(&r.2, "steps")).next()
        });
        // Samples beyond two actors' in the updates since the scale.
        let since: Vec<u64> = rows
            .windows(2)
            .filter(|w| w[0].1 >= before.last().map_or(0, |r| r.1))
            .map(|w| (w[1].0 - w[0].0).saturating_sub(two))
            .collect();
        let trained = since.iter().sum::<u64>() / per_actor.max(1);
        // Its steps so far, in rollouts (an actor's steps are its samples).
        if let (Some(chunks), Some(doc)) = (third.map(|s| s as u64 / per_actor.max(1)).filter(|c| *c >= 1), &doc) {
            let dropped =
                learner_stat(doc, "dropped_samples").saturating_sub(dropped_before).div_ceil(per_actor.max(1));
            eprintln!("compose: third actor published {chunks} rollouts: {trained} trained on, {dropped} dropped");
            if dropped > 2 {
                project.fail(&format!("the learner dropped {dropped} rollouts after the third actor came up (> 2)"));
            }
            if trained + dropped + 4 < chunks {
                project.fail(&format!(
                    "of the third actor's {chunks} rollouts the learner trained on {trained} and dropped {dropped} \
                     (updates' extra samples {since:?})"
                ));
            }
            looks += 1;
            if looks >= 3 && trained >= 3 {
                break (chunks, trained, dropped);
            }
        }
        if Instant::now() > deadline {
            project.fail(&format!("no third actor trained on within 90 s of --scale actor=3 (status: {doc:?})"));
        }
    };
    let doc = project.status().unwrap_or_else(|| project.fail("status after the scale failed"));
    let actors = roles(&doc).iter().filter(|r| r.0 == "actor").count();
    if actors != 3 {
        project.fail(&format!("status lists {actors} actors after --scale actor=3"));
    }
    eprintln!(
        "compose: third actor: {trained} of its {chunks} rollouts trained on, {dropped} dropped, {:.0} s after --scale; \
         whole test {:.0} s",
        t.elapsed().as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
    drop(project);
    let _ = std::fs::remove_dir_all(&logs);
}
