//! Frame-sized buffers that the kernel may back with transparent huge pages.
//!
//! A one-shot separation of 25 frames of 2048×2048 RGB allocates its state and outputs fresh
//! (4 × 50 MB); with 4 KiB pages the first touch of those buffers costs ~51 000 page faults,
//! about a third of the whole run (`skinrig bench throughput`, cold against warm). Where the
//! kernel's THP mode is `madvise` (the default on many distributions), asking for huge pages
//! turns that into ~100 faults. Nothing else changes: the memory is the same zeroed `Vec`.

/// `n` zeroed samples; large buffers are advised to use huge pages before their first touch.
pub(crate) fn zeroed_f32(n: usize) -> Vec<f32> {
    let v = vec![0.0f32; n];
    advise_huge_pages(&v);
    v
}

#[cfg(target_os = "linux")]
fn advise_huge_pages(v: &[f32]) {
    const HUGE: usize = 2 << 20;
    let bytes = std::mem::size_of_val(v);
    // Below a few huge pages the faults are few anyway, and the rounding below would waste
    // most of the range.
    if bytes < 4 * HUGE {
        return;
    }
    let start = v.as_ptr() as usize;
    let (a, z) = (start.next_multiple_of(HUGE), (start + bytes) / HUGE * HUGE);
    if z <= a {
        return;
    }
    // SAFETY: [a, z) lies inside `v`'s allocation (rounded inwards to whole huge pages).
    // MADV_HUGEPAGE only changes how the kernel backs pages of this mapping, never their
    // contents or validity; a failure (e.g. THP disabled) leaves the buffer as it was.
    let rc = unsafe { libc::madvise(a as *mut libc::c_void, z - a, libc::MADV_HUGEPAGE) };
    if rc != 0 {
        tracing::trace!("madvise(MADV_HUGEPAGE) refused; using normal pages");
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages(_: &[f32]) {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_zeroed_whatever_their_size() {
        for n in [0, 1, 1000, 3 << 20] {
            let v = zeroed_f32(n);
            assert_eq!(v.len(), n);
            assert!(v.iter().all(|&x| x == 0.0));
        }
    }
}
