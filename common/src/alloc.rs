//! Keeps large allocations on the heap instead of fresh `mmap` pages.
//!
//! glibc serves requests above its mmap threshold with a fresh mapping and
//! hands freed memory at the top of the heap back to the kernel past its
//! trim threshold (the two start at 128 KiB and 256 KiB and only grow as
//! mapped blocks are freed, to at most 32 and 64 MiB). libtorch allocates a
//! PPO step's large temporaries anew on every step: the activations and
//! their gradients (9 MB for the first convolution's output of a 32-frame
//! batch in float32), the batch itself (19 MB for RGB+SS), the bfloat16
//! copies of the weights. Each comes back as zeroed pages the step then
//! page-faults in. Measured with `learner/examples/step_phases.rs` on the
//! 2-core dev machine (thesis network, SS, batch 32, alternating runs), a
//! float32 step took 62-69 ms without these settings and 55-58 ms with
//! them; a bfloat16 step 40-41 ms and 32-36 ms.

//!
//! The price: up to [`LARGE`] of freed memory at the top of each heap stays
//! with the process instead of going back to the kernel, which suits
//! services that allocate the same tensors every step.

/// The mmap and trim thresholds set by [`keep_large_allocations`]: larger
/// than any tensor segdoom allocates, small enough to fit glibc's `int`.
pub const LARGE: usize = 1 << 30;

/// glibc up to 2.34 refuses an mmap threshold above half its 64 MiB arena
/// heap; this is the most it takes there.
pub const OLD_GLIBC_MAX: usize = 32 << 20;

/// Makes glibc keep allocations up to [`LARGE`] (or, where glibc refuses
/// that, [`OLD_GLIBC_MAX`]) on the heap, for the whole process. Returns the
/// mmap threshold the allocator took, `None` where it took none (always
/// off glibc, where there is nothing to set).
pub fn keep_large_allocations() -> Option<usize> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // glibc's mallopt parameters (malloc.h).
        const M_TRIM_THRESHOLD: std::ffi::c_int = -1;
        const M_MMAP_THRESHOLD: std::ffi::c_int = -3;
        unsafe extern "C" {
            fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
        }
        // SAFETY: mallopt only changes allocator tunables; glibc serialises it
        // against concurrent allocation with the arena locks.
        let set = |param, value: usize| unsafe { mallopt(param, value as std::ffi::c_int) == 1 };
        let taken = [LARGE, OLD_GLIBC_MAX].into_iter().find(|&v| set(M_MMAP_THRESHOLD, v))?;
        set(M_TRIM_THRESHOLD, LARGE).then_some(taken)
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        None
    }
}

/// Payloads at least this large that a role refuses are followed by
/// [`trim`]: kept freed memory is the point of [`keep_large_allocations`]
/// for what a role does every step, not for a flood's garbage.
pub const TRIM_AFTER_REFUSED: usize = 8 << 20;

/// Hands the freed memory of every arena back to the kernel (glibc's
/// `malloc_trim`; nothing elsewhere). With [`keep_large_allocations`], a
/// refused 50 MB message would otherwise stay with the process, once per
/// thread arena that touched it: measured under the flood test, the
/// learner's resident memory rose by ~200 MiB for 50 MB messages where the
/// messages in flight account for ~100.
pub fn trim() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> std::ffi::c_int;
        }
        // SAFETY: malloc_trim only releases free memory, under the arena locks.
        unsafe {
            malloc_trim(0);
        }
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    /// glibc's `struct mallinfo2` (malloc.h, glibc 2.33+).
    #[repr(C)]
    #[derive(Default)]
    struct MallInfo2 {
        arena: usize,
        ordblks: usize,
        smblks: usize,
        hblks: usize,
        hblkhd: usize,
        usmblks: usize,
        fsmblks: usize,
        uordblks: usize,
        fordblks: usize,
        keepcost: usize,
    }

    unsafe extern "C" {
        fn mallinfo2() -> MallInfo2;
    }

    /// Bytes the allocator holds in separate mappings while a 40 MiB buffer
    /// (over glibc's 32 MiB ceiling, under a thread arena's 64 MiB heap) lives.
    fn mapped_while_allocated() -> usize {
        let v: Vec<u8> = Vec::with_capacity(40 << 20);
        let v = std::hint::black_box(v);
        // SAFETY: mallinfo2 only reads the allocator's counters.
        let mapped = unsafe { mallinfo2() }.hblkhd;
        drop(v);
        mapped
    }

    #[test]
    fn large_buffers_come_from_the_heap() {
        // SAFETY: as above.
        let before = unsafe { mallinfo2() }.hblkhd;
        assert!(mapped_while_allocated() >= before + (40 << 20), "glibc's default maps a 40 MiB buffer on its own");
        let taken = keep_large_allocations().expect("glibc refused the thresholds");
        if taken > 40 << 20 {
            let mapped = mapped_while_allocated();
            assert!(mapped < before + (40 << 20), "still mapped: {mapped} bytes against {before} before");
        } else {
            // glibc <= 2.34: 32 MiB is the most it takes, below the probe.
            assert_eq!(taken, OLD_GLIBC_MAX);
        }
    }
}
