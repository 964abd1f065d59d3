#!/bin/sh
# The vivid guest's test cases (run by the guest's /init, see scripts/vivid-guest): each case
# runs the real `skinrig` CLI as a user would, against vivid's /dev/video0, and leaves its JSON
# report (stdout), stderr and exit status in reports/ on the host share. tests/v4l2_vivid.rs
# asserts on the reports; this script checks only exit statuses and panics, and writes one line
# per case to `results` ("ok ..." or "FAIL ..."), then "ALL DONE". Its exit status is the number
# of failed cases.
#
# Driver state persists between cases (vivid keeps controls and format): a case that changes a
# fault-injection control puts it back. `disconnect` unregisters the node until every file on it
# is closed, so it runs last.

H="$1"
S=/usr/bin/skinrig
R="$H/reports"
RES="$H/results"
CAM=v4l2:/dev/video0
# Per-frame debug lines from the V4L2 backend: the mid-stream cases wait on them.
export RUST_LOG=warn,skinrig::rig::camera::v4l2=debug,skinrig::rig::camera::nokhwa=debug
export NO_COLOR=1
: >"$RES"
fails=0

uptime_s() { cut -d' ' -f1 /proc/uptime; }

# check NAME WANT RC: records the outcome of a case.
check() {
  name="$1"; want="$2"; rc="$3"
  echo "$rc" >"$R/$name.rc"
  if grep -q 'panicked at' "$R/$name.stderr"; then
    echo "FAIL $name: skinrig panicked (see reports/$name.stderr)" >>"$RES"
    fails=$((fails + 1))
  elif [ "$rc" != "$want" ]; then
    echo "FAIL $name: exit status $rc, expected $want (see reports/$name.stderr)" >>"$RES"
    fails=$((fails + 1))
  else
    echo "ok $name (exit $rc, guest time $(uptime_s) s)" >>"$RES"
  fi
}

# run_case NAME WANT ARGS...: one skinrig run, at most 60 s.
run_case() {
  name="$1"; want="$2"; shift 2
  echo "== $name: skinrig $*"
  timeout -s KILL 60 "$S" "$@" >"$R/$name.json" 2>"$R/$name.stderr"
  check "$name" "$want" "$?"
}

# The backend's per-frame debug line that wait_frames counts.
MARK='v4l2 frame received'

# wait_frames STDERR N PID: waits until the backend has logged N received frames (at most
# 30 s, and not past the process's exit). Returns non-zero if that did not happen.
wait_frames() {
  i=0
  # The file may not exist yet: the background job creates it.
  while [ "$(cat "$1" 2>/dev/null | grep -c "$MARK")" -lt "$2" ]; do
    kill -0 "$3" 2>/dev/null || return 1
    i=$((i + 1))
    [ "$i" -gt 600 ] && return 1
    sleep 0.05
  done
  return 0
}

# mid_stream NAME WANT CONTROL ARGS...: starts a capture, presses the vivid button CONTROL
# with v4l2-ctl after 5 frames arrived, and waits for skinrig to finish. The shell holds the
# node open meanwhile: vivid re-registers a `disconnect`ed device as soon as the last other
# file on it closes (v4l2-ctl's, here), which would end the disconnect before skinrig's next
# ioctl could see it; a real unplug does not come back either.
mid_stream() {
  name="$1"; want="$2"; control="$3"; shift 3
  echo "== $name: skinrig $* (v4l2-ctl -c $control=1 after 5 frames)"
  timeout -s KILL 60 "$S" "$@" >"$R/$name.json" 2>"$R/$name.stderr" &
  pid=$!
  exec 3<>/dev/video0
  if wait_frames "$R/$name.stderr" 5 "$pid"; then
    v4l2-ctl -d /dev/video0 -c "$control=1" >"$R/$name.v4l2ctl.txt" 2>&1
    ctl_rc=$?
    echo "pressed $control at guest time $(uptime_s) s, v4l2-ctl exit $ctl_rc" >>"$R/$name.v4l2ctl.txt"
  else
    echo "FAIL $name: skinrig did not report 5 frames (see reports/$name.stderr)" >>"$RES"
    fails=$((fails + 1))
  fi
  wait "$pid"
  rc=$?
  exec 3<&-
  check "$name" "$want" "$rc"
}

v4l2-ctl -d /dev/video0 --all >"$R/driver.txt" 2>&1

# 1. The listing.
run_case cameras 0 cameras --json

# 2. Format negotiation and read-back, gain after gain_automatic=0, YUYV → RGB.
run_case negotiate 0 camera test $CAM --trigger free-run --format YUYV --width 640 --height 480 \
  --fps 25 --frames 3 --set gain_automatic=0 --set gain=77 --json
# What the driver holds afterwards, read by another program.
v4l2-ctl -d /dev/video0 -C gain_automatic -C gain -V -P >"$R/negotiate.v4l2ctl.txt" 2>&1

# 3. A size the driver does not offer: what it rounded to.
run_case odd_size 0 camera test $CAM --format GREY --width 1000 --height 700 --fps 25 \
  --frames 1 --json
v4l2-ctl -d /dev/video0 -V -P >"$R/odd_size.v4l2ctl.txt" 2>&1

# The streaming cases use 320x180 GREY: a debug build in this emulated guest converts a
# 640x480 YUYV frame in far more than the 40 ms between frames, and a consumer that falls
# behind makes the driver drop frames of its own accord.
SMALL="--format GREY --width 320 --height 180 --fps 25"

# 4. 20 free-running frames: consecutive sequence numbers, increasing timestamps. At 10 Hz, so
# that a busy host slowing the emulated CPU does not make the driver drop frames.
run_case freerun 0 camera test $CAM --trigger free-run --format GREY --width 320 --height 180 \
  --fps 10 --frames 20 --json

# 5. 16-bit greyscale: one channel of counts up to 65535.
run_case y16 0 camera test $CAM --format Y16 --width 320 --height 180 --fps 25 --frames 3 --json

# 6. A compressed format vivid does not offer: a clear error naming what it offers.
run_case mjpeg 1 camera test $CAM --format MJPG --frames 1 --json

# 7. 20 % of buffers dropped by the driver: sequence gaps counted as lost, no wrong frame.
run_case drops 0 camera test $CAM $SMALL --frames 30 --set percentage_of_dropped_buffers=20 --json
v4l2-ctl -d /dev/video0 -c percentage_of_dropped_buffers=0

# 8. STREAMON fails (vivid's one-shot injection): exit 1 with the driver's error.
run_case streamon 1 camera test $CAM $SMALL --frames 5 --set inject_vidioc_streamon_error=1 --json

# 9. One buffer flagged V4L2_BUF_FLAG_ERROR mid-stream: discarded, counted, capture goes on.
mid_stream buf_error 0 inject_v4l2_buf_flag_error camera test $CAM $SMALL --frames 30 --json

# 10. A fatal streaming error mid-stream (vb2_queue_error: DQBUF answers EIO from then on).
mid_stream fatal 1 inject_fatal_streaming_error camera test $CAM $SMALL --frames 500 --json

# 11–14. The nokhwa backend through the same driver: free-run only, frames counted by skinrig
# (nokhwa passes on no driver sequence number), docs/nokhwa.md.
if grep -A2 '"backend": "nokhwa"' "$R/cameras.json" | grep -q '"built": true'; then
  NK=nokhwa:0
  # nokhwa opens only a device currently set to a format it knows, and it calls 8-bit grey
  # GRAY where V4L2 says GREY: a clear error, not a hang or a panic.
  v4l2-ctl -d /dev/video0 -v width=320,height=180,pixelformat=GREY
  run_case nokhwa_grey 1 camera test $NK --frames 1 --json
  v4l2-ctl -d /dev/video0 -v width=640,height=480,pixelformat=YUYV
  run_case nokhwa_freerun 0 camera test $NK --format YUYV --width 320 --height 180 --fps 10 \
    --frames 10 --set gain_automatic=0 --set gain=77 --json
  v4l2-ctl -d /dev/video0 -C gain_automatic -C gain -V -P >"$R/nokhwa_freerun.v4l2ctl.txt" 2>&1
  run_case nokhwa_software 1 camera test $NK --trigger software --width 320 --height 180 \
    --frames 1 --json
  # Frames the driver drops: nokhwa shows no gap in its count; only the stamps show them.
  run_case nokhwa_drops 0 camera test $NK --format YUYV --width 320 --height 180 --fps 10 \
    --frames 20 --set percentage_of_dropped_buffers=50 --json
  v4l2-ctl -d /dev/video0 -c percentage_of_dropped_buffers=0
else
  echo "skip nokhwa: not in this build" >>"$RES"
fi

# 15. The device disconnects mid-stream (last: vivid brings the node back only once every file
# on it is closed).
mid_stream disconnect 1 disconnect camera test $CAM $SMALL --frames 500 --json
ls -l /dev/video* >"$R/after-disconnect.txt" 2>&1

# 16. The same through nokhwa, once the node is back (vivid re-registers it when the last file
# on it closes): nokhwa's frame() blocks, so this checks the error arrives rather than a hang.
if [ -n "${NK:-}" ]; then
  i=0
  while [ ! -e /dev/video0 ] && [ "$i" -lt 100 ]; do sleep 0.05; i=$((i + 1)); done
  v4l2-ctl -d /dev/video0 -v width=320,height=180,pixelformat=YUYV
  MARK='nokhwa frame received'
  mid_stream nokhwa_disconnect 1 disconnect camera test $NK --format YUYV --width 320 \
    --height 180 --fps 25 --frames 500 --json
fi

echo "ALL DONE" >>"$RES"
exit "$fails"
