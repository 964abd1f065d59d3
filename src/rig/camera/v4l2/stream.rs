//! Memory-mapped streaming over the raw ioctls: REQBUFS, QUERYBUF, mmap, QBUF, STREAMON; DQBUF
//! after a `poll()` with a timeout; STREAMOFF, munmap, REQBUFS 0 when done.
//!
//! Written here instead of using `v4l::io::mmap::Stream` (0.14.0), whose first `next()` queues
//! every buffer again (half the frames are lost if `start()` was called), which waits forever
//! without `set_timeout`, hands out the whole buffer instead of `bytesused`, and whose `Drop`
//! panics when STREAMOFF fails with anything but ENODEV. Here a buffer is copied out and queued
//! again at once, so the driver is short of buffers only for the length of a copy; nothing on
//! the way down panics, whatever the driver answers.

use std::io;
use std::os::fd::RawFd;
use std::ptr::NonNull;

use tracing::{debug, warn};

use super::sys::{self, raw};

/// One driver buffer mapped into this process.
struct Mapping {
    ptr: NonNull<u8>,
    len: usize,
}

// SAFETY: the mapping is owned by this value alone and only read through `&self` while the
// buffer is dequeued (the driver does not write to it then); moving it to another thread moves
// that ownership.
unsafe impl Send for Mapping {}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: `ptr`/`len` are exactly what mmap returned, unmapped once, here.
        if unsafe { libc::munmap(self.ptr.as_ptr().cast(), self.len) } != 0 {
            warn!(error = %io::Error::last_os_error(), "munmap of a V4L2 buffer failed");
        }
    }
}

/// A dequeued buffer: which one, and its metadata.
pub struct Dequeued {
    pub index: usize,
    pub bytes_used: usize,
    pub flags: u32,
    pub sequence: u32,
    /// The stamp as the driver wrote it, ns (`None`: negative or overflowing).
    pub timestamp_ns: Option<u64>,
}

/// What went wrong in a stream call, with the ioctl that failed.
#[derive(Debug)]
pub struct StreamError {
    pub call: &'static str,
    pub error: io::Error,
}

impl StreamError {
    fn new(call: &'static str, error: io::Error) -> Self {
        Self { call, error }
    }
}

impl std::fmt::Display for StreamError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} failed: {}", self.call, self.error)
    }
}

pub struct Stream {
    fd: RawFd,
    buffers: Vec<Mapping>,
    streaming: bool,
}

fn buffer_struct(index: u32) -> raw::v4l2_buffer {
    let mut b: raw::v4l2_buffer = sys::zeroed();
    b.index = index;
    b.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
    b.memory = sys::MEMORY_MMAP;
    b
}

impl Stream {
    /// Requests `count` buffers, maps and queues them, and starts streaming. On failure
    /// everything done so far is undone before the error returns. `fd` must outlive the stream
    /// (the camera drops its stream before its file).
    pub fn start(fd: RawFd, count: u32) -> Result<Self, StreamError> {
        let mut req: raw::v4l2_requestbuffers = sys::zeroed();
        req.count = count;
        req.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        req.memory = sys::MEMORY_MMAP;
        sys::reqbufs(fd, &mut req).map_err(|e| StreamError::new("VIDIOC_REQBUFS", e))?;
        // From here on, `stream`'s Drop releases whatever was set up.
        let mut stream = Self {
            fd,
            buffers: Vec::new(),
            streaming: false,
        };
        if req.count == 0 {
            return Err(StreamError::new(
                "VIDIOC_REQBUFS",
                io::Error::other("the driver granted no mmap buffers"),
            ));
        }
        if req.count != count {
            debug!(
                asked = count,
                granted = req.count,
                "driver changed the buffer count"
            );
        }
        for index in 0..req.count {
            let mut b = buffer_struct(index);
            sys::querybuf(fd, &mut b).map_err(|e| StreamError::new("VIDIOC_QUERYBUF", e))?;
            let len = b.length as usize;
            // SAFETY: for MMAP buffers QUERYBUF fills `m.offset`.
            let offset = unsafe { b.m.offset };
            // SAFETY: a fresh shared read-only mapping of the driver's buffer at the offset it
            // gave; the result is checked before use.
            let ptr = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ,
                    libc::MAP_SHARED,
                    fd,
                    offset as libc::off_t,
                )
            };
            if ptr == libc::MAP_FAILED || len == 0 {
                return Err(StreamError::new("mmap", io::Error::last_os_error()));
            }
            let Some(ptr) = NonNull::new(ptr.cast::<u8>()) else {
                return Err(StreamError::new("mmap", io::Error::other("null mapping")));
            };
            stream.buffers.push(Mapping { ptr, len });
        }
        for index in 0..req.count {
            stream.queue(index as usize)?;
        }
        sys::streamon(fd).map_err(|e| StreamError::new("VIDIOC_STREAMON", e))?;
        stream.streaming = true;
        Ok(stream)
    }

    pub fn buffer_count(&self) -> usize {
        self.buffers.len()
    }

    /// Gives buffer `index` back to the driver.
    pub fn queue(&mut self, index: usize) -> Result<(), StreamError> {
        let index = u32::try_from(index)
            .map_err(|_| StreamError::new("VIDIOC_QBUF", io::Error::other("bad index")))?;
        let mut b = buffer_struct(index);
        sys::qbuf(self.fd, &mut b).map_err(|e| StreamError::new("VIDIOC_QBUF", e))
    }

    /// Takes the oldest filled buffer, if one is ready (the node is non-blocking: EAGAIN is
    /// `Ok(None)`).
    pub fn dequeue(&mut self) -> Result<Option<Dequeued>, StreamError> {
        let mut b = buffer_struct(0);
        match sys::dqbuf(self.fd, &mut b) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
            Err(e) => return Err(StreamError::new("VIDIOC_DQBUF", e)),
        }
        let index = b.index as usize;
        let Some(mapping) = self.buffers.get(index) else {
            return Err(StreamError::new(
                "VIDIOC_DQBUF",
                io::Error::other(format!(
                    "the driver returned buffer {index} of {}",
                    self.buffers.len()
                )),
            ));
        };
        let sec = u64::try_from(b.timestamp.tv_sec).ok();
        let usec = u64::try_from(b.timestamp.tv_usec).ok();
        let timestamp_ns = match (sec, usec) {
            (Some(s), Some(us)) => s
                .checked_mul(1_000_000_000)
                .and_then(|ns| ns.checked_add(us.saturating_mul(1000))),
            _ => None,
        };
        Ok(Some(Dequeued {
            index,
            // Never past the mapping, whatever the driver claims.
            bytes_used: (b.bytesused as usize).min(mapping.len),
            flags: b.flags,
            sequence: b.sequence,
            timestamp_ns,
        }))
    }

    /// The filled part of a dequeued buffer.
    pub fn bytes(&self, d: &Dequeued) -> &[u8] {
        match self.buffers.get(d.index) {
            // SAFETY: the mapping is `len` readable bytes, `bytes_used <= len`, and the buffer is
            // dequeued (the driver does not write to it) until it is queued again, which needs
            // `&mut self` and so cannot overlap this borrow.
            Some(m) => unsafe { std::slice::from_raw_parts(m.ptr.as_ptr(), d.bytes_used) },
            None => &[],
        }
    }
}

impl Drop for Stream {
    /// STREAMOFF, unmap, free the buffers. Errors are logged (ENODEV, a device that is gone,
    /// only at debug level: it is the expected answer after a disconnect); nothing panics.
    fn drop(&mut self) {
        if self.streaming {
            match sys::streamoff(self.fd) {
                Ok(()) => {}
                Err(e) if sys::is_gone(&e) => debug!("VIDIOC_STREAMOFF: device gone ({e})"),
                Err(e) => warn!("VIDIOC_STREAMOFF failed: {e}"),
            }
        }
        // Unmap before REQBUFS 0: the kernel refuses to free buffers that are still mapped.
        let had_buffers = !self.buffers.is_empty();
        self.buffers.clear();
        let mut req: raw::v4l2_requestbuffers = sys::zeroed();
        req.count = 0;
        req.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        req.memory = sys::MEMORY_MMAP;
        match sys::reqbufs(self.fd, &mut req) {
            Ok(()) => {}
            Err(e) if sys::is_gone(&e) => debug!("VIDIOC_REQBUFS 0: device gone ({e})"),
            Err(e) if had_buffers => warn!("VIDIOC_REQBUFS 0 (freeing the buffers) failed: {e}"),
            Err(e) => debug!("VIDIOC_REQBUFS 0 failed: {e}"),
        }
    }
}
