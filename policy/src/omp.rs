//! Running a job on libtorch's own OpenMP team.
//!
//! libtorch's CPU kernels run on a libgomp team whose threads spin for a
//! while after each parallel region, waiting for the next. Threads of our
//! own started between two torch ops (the minibatch decode) then share the
//! cores with those spinning threads: on 2 cores a 2-thread decode of a bf16
//! RGB+SS batch took 2.8 ms after a matmul against 1.4-1.6 ms on idle cores.
//! Handing the job to the same team (libgomp's `GOMP_parallel`, what an
//! `omp parallel` region compiles to) puts it on the threads that are
//! already running. libgomp is found at run time, so a libtorch built with
//! another OpenMP (or none) just gets `Ok(false)` and the caller's threads,
//! as does a process started with `SEGDOOM_OWN_DECODE_THREADS=1` (to compare
//! the two).

use std::ffi::{c_char, c_uint, c_void};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

/// `void GOMP_parallel(void (*fn)(void *), void *data, unsigned num_threads, unsigned flags)`.
type GompParallel = unsafe extern "C" fn(extern "C" fn(*mut c_void), *mut c_void, c_uint, c_uint);

unsafe extern "C" {
    fn dlsym(handle: *mut c_void, symbol: *const c_char) -> *mut c_void;
}

fn gomp_parallel() -> Option<GompParallel> {
    static FOUND: OnceLock<Option<GompParallel>> = OnceLock::new();
    *FOUND.get_or_init(|| {
        if std::env::var_os("SEGDOOM_OWN_DECODE_THREADS").is_some_and(|v| v == "1") {
            return None;
        }
        // SAFETY: dlsym with RTLD_DEFAULT (a null handle on glibc) only looks
        // the name up among the loaded objects.
        let p = unsafe { dlsym(std::ptr::null_mut(), c"GOMP_parallel".as_ptr()) };
        // SAFETY: libgomp's GOMP_parallel has this signature (its ABI since GCC 4.9).
        (!p.is_null()).then(|| unsafe { std::mem::transmute::<*mut c_void, GompParallel>(p) })
    })
}

/// What `GOMP_parallel` hands each thread of the team.
struct Job<'a> {
    work: &'a (dyn Fn() + Sync),
    panicked: AtomicBool,
}

extern "C" fn run_job(data: *mut c_void) {
    // SAFETY: `data` is the `Job` that `run_on_team` passed, alive until
    // GOMP_parallel returns, which is after every thread has left here; it
    // is only read (through shared references).
    let job = unsafe { &*data.cast_const().cast::<Job<'_>>() };
    // A panic must not unwind into C.
    if std::panic::catch_unwind(std::panic::AssertUnwindSafe(job.work)).is_err() {
        job.panicked.store(true, Ordering::Relaxed);
    }
}

/// Runs `work` once on each of up to `threads` threads of libtorch's OpenMP
/// team (the calling thread among them) and returns when all are done:
/// `Ok(true)`, or `Ok(false)` without running it when libgomp is not loaded.
/// `work` must share its work out itself (an atomic counter), since the team
/// may have fewer threads. `Err(())` when it panicked on a thread.
pub(crate) fn run_on_team(threads: usize, work: &(dyn Fn() + Sync)) -> Result<bool, ()> {
    let Some(parallel) = gomp_parallel() else { return Ok(false) };
    let job = Job { work, panicked: AtomicBool::new(false) };
    let threads = c_uint::try_from(threads.max(1)).unwrap_or(1);
    // SAFETY: `run_job` only reads `job` while GOMP_parallel runs, which
    // joins its team before returning, and `work` is Sync.
    unsafe { parallel(run_job, std::ptr::from_ref(&job).cast_mut().cast(), threads, 0) };
    if job.panicked.load(Ordering::Relaxed) { Err(()) } else { Ok(true) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;
    use std::sync::atomic::AtomicUsize;

    /// libtorch's libgomp is loaded, its team runs the work on its own
    /// threads, and a panic comes back as an error.
    #[test]
    fn work_runs_on_the_torch_team() {
        let _ = tch::Tensor::ones([64, 64], (tch::Kind::Float, tch::Device::Cpu))
            .matmul(&tch::Tensor::ones([64, 64], (tch::Kind::Float, tch::Device::Cpu)));
        let next = AtomicUsize::new(0);
        let done = Mutex::new(Vec::new());
        let threads = Mutex::new(std::collections::HashSet::new());
        let work = || {
            threads.lock().unwrap().insert(std::thread::current().id());
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= 100 {
                    break;
                }
                done.lock().unwrap().push(i);
            }
        };
        assert_eq!(run_on_team(2, &work), Ok(true), "libtorch's libgomp must be found");
        let mut done = done.into_inner().unwrap();
        done.sort_unstable();
        assert_eq!(done, (0..100).collect::<Vec<_>>());
        assert!(threads.lock().unwrap().contains(&std::thread::current().id()), "the caller is in the team");
        assert_eq!(run_on_team(2, &|| panic!("in the team")), Err(()));
    }
}
