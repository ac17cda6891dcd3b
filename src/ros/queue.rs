//! The bounded queue between the DDS thread (which only takes messages off the wire) and the
//! inference thread (which drives the pipeline).
//!
//! The DDS thread never waits for inference: when the queue is full it makes room by the
//! configured [`Overload`] policy, and every message it throws away is counted
//! ([`QueueStats`]) and shows up in the diagnostics. So a slow model costs frames, never
//! unbounded memory or latency. A std `Mutex` + `Condvar` is enough here: one producer, one
//! consumer, and the consumer takes the whole backlog at once.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::msg::{Objects, Skeleton};

/// What to drop when inference falls behind and the queue is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Overload {
    /// Drop the oldest `hop` queued frames at once (one inference's worth), with the objects
    /// messages queued before them: the pipeline skips whole hops and the frames it does see
    /// stay in contiguous runs of at least one hop.
    SkipHops,
    /// Drop only the single oldest queued frame (or objects message).
    DropOldest,
}

/// One input message as the DDS thread received it.
#[derive(Debug, Clone)]
pub enum Input {
    /// A skeleton message (one frame) and when it was taken off the wire.
    Skeleton(Skeleton, Instant),
    /// An objects message and when it was taken off the wire.
    Objects(Objects, Instant),
}

impl Input {
    /// When the message was taken off the wire.
    pub fn received(&self) -> Instant {
        match self {
            Input::Skeleton(_, t) | Input::Objects(_, t) => *t,
        }
    }
}

/// Counts of the queue's work.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct QueueStats {
    /// Skeleton messages queued.
    pub frames_queued: u64,
    /// Objects messages queued.
    pub objects_queued: u64,
    /// Skeleton messages (frames) dropped because inference fell behind.
    pub frames_skipped_backpressure: u64,
    /// Objects messages dropped because inference fell behind.
    pub objects_skipped_backpressure: u64,
    /// Times the overload policy ran.
    pub overloads: u64,
    /// Deepest backlog of frames seen.
    pub max_frames_waiting: u64,
    /// Samples that could not be decoded as their topic's type (never queued).
    pub decode_errors: u64,
}

struct State {
    items: VecDeque<Input>,
    policy: Overload,
    max_frames: usize,
    max_objects: usize,
    frames: usize,
    objects: usize,
    closed: bool,
    stats: QueueStats,
}

/// The bounded input queue (see the module docs).
pub struct InputQueue {
    state: Mutex<State>,
    ready: Condvar,
    hop: usize,
}

impl InputQueue {
    /// A queue holding at most `max_frames` skeleton and `max_objects` objects messages;
    /// `hop` is the pipeline's hop (frames dropped at once by [`Overload::SkipHops`]).
    pub fn new(policy: Overload, max_frames: usize, max_objects: usize, hop: usize) -> Self {
        InputQueue {
            state: Mutex::new(State {
                items: VecDeque::new(),
                policy,
                max_frames: max_frames.max(1),
                max_objects: max_objects.max(1),
                frames: 0,
                objects: 0,
                closed: false,
                stats: QueueStats::default(),
            }),
            ready: Condvar::new(),
            hop: hop.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A panic while holding the lock leaves plain counters and a deque: still usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues one message, making room by the overload policy; `false` once closed.
    pub fn push(&self, input: Input) -> bool {
        let mut s = self.lock();
        if s.closed {
            return false;
        }
        match &input {
            Input::Skeleton(..) => {
                if s.frames >= s.max_frames {
                    s.stats.overloads += 1;
                    let n = match s.policy {
                        Overload::SkipHops => self.hop.min(s.frames),
                        Overload::DropOldest => 1,
                    };
                    self.drop_frames(&mut s, n);
                }
                s.frames += 1;
                s.stats.frames_queued += 1;
                s.stats.max_frames_waiting = s.stats.max_frames_waiting.max(s.frames as u64);
            }
            Input::Objects(..) => {
                if s.objects >= s.max_objects {
                    s.stats.overloads += 1;
                    if let Some(i) = s.items.iter().position(|x| matches!(x, Input::Objects(..))) {
                        s.items.remove(i);
                        s.objects -= 1;
                        s.stats.objects_skipped_backpressure += 1;
                    }
                }
                s.objects += 1;
                s.stats.objects_queued += 1;
            }
        }
        s.items.push_back(input);
        drop(s);
        self.ready.notify_one();
        true
    }

    /// Drops the oldest `n` frames; with [`Overload::SkipHops`] also the objects messages
    /// queued before the last dropped frame (they belong to the skipped stretch of time).
    fn drop_frames(&self, s: &mut State, n: usize) {
        let mut dropped = 0;
        let mut i = 0;
        while dropped < n && i < s.items.len() {
            match s.items[i] {
                Input::Skeleton(..) => {
                    s.items.remove(i);
                    s.frames -= 1;
                    s.stats.frames_skipped_backpressure += 1;
                    dropped += 1;
                }
                Input::Objects(..) if s.policy == Overload::SkipHops => {
                    s.items.remove(i);
                    s.objects -= 1;
                    s.stats.objects_skipped_backpressure += 1;
                }
                Input::Objects(..) => i += 1,
            }
        }
        if dropped > 0 {
            tracing::debug!(dropped, "inference behind: frames skipped");
        }
    }

    /// Changes the overload policy and the queue bounds (live parameters of the node); a
    /// backlog over the new bounds is trimmed by the next push.
    pub fn set_limits(&self, policy: Overload, max_frames: usize, max_objects: usize) {
        let mut s = self.lock();
        s.policy = policy;
        s.max_frames = max_frames.max(1);
        s.max_objects = max_objects.max(1);
    }

    /// Takes the whole backlog, waiting up to `timeout` for the first message. Returns an
    /// empty batch on timeout and `None` once the queue is closed and empty.
    pub fn pop_all(&self, timeout: Duration) -> Option<Vec<Input>> {
        let deadline = Instant::now() + timeout;
        let mut s = self.lock();
        loop {
            if !s.items.is_empty() {
                s.frames = 0;
                s.objects = 0;
                return Some(s.items.drain(..).collect());
            }
            if s.closed {
                return None;
            }
            let now = Instant::now();
            if now >= deadline {
                return Some(Vec::new());
            }
            s = self
                .ready
                .wait_timeout(s, deadline - now)
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }

    /// Refuses further input; what is queued can still be taken.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Counts a sample that could not be decoded.
    pub fn count_decode_error(&self) {
        self.lock().stats.decode_errors += 1;
    }

    /// Counts so far.
    pub fn stats(&self) -> QueueStats {
        self.lock().stats
    }

    /// Frames waiting now.
    pub fn frames_waiting(&self) -> usize {
        self.lock().frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Header, Time};

    fn skel(i: i32) -> Input {
        Input::Skeleton(
            Skeleton {
                header: Header {
                    stamp: Time { sec: i, nanosec: 0 },
                    frame_id: String::new(),
                },
                ..Default::default()
            },
            Instant::now(),
        )
    }

    fn objs(i: i32) -> Input {
        Input::Objects(
            Objects {
                header: Header {
                    stamp: Time { sec: i, nanosec: 0 },
                    frame_id: String::new(),
                },
                objects: vec![],
            },
            Instant::now(),
        )
    }

    fn stamps(items: &[Input]) -> Vec<(char, i32)> {
        items
            .iter()
            .map(|x| match x {
                Input::Skeleton(s, _) => ('s', s.header.stamp.sec),
                Input::Objects(o, _) => ('o', o.header.stamp.sec),
            })
            .collect()
    }

    #[test]
    fn skip_hops_drops_whole_hops_and_their_objects() {
        let q = InputQueue::new(Overload::SkipHops, 4, 100, 2);
        for i in 0..4 {
            assert!(q.push(skel(i)));
            assert!(q.push(objs(i)));
        }
        // Full: the fifth frame drops frames 0 and 1 and the objects queued before frame 1.
        q.push(skel(4));
        let st = q.stats();
        assert_eq!(st.frames_skipped_backpressure, 2);
        assert_eq!(st.objects_skipped_backpressure, 1);
        let got = q.pop_all(Duration::ZERO).unwrap();
        assert_eq!(
            stamps(&got),
            vec![('o', 1), ('s', 2), ('o', 2), ('s', 3), ('o', 3), ('s', 4)]
        );
        assert_eq!(q.frames_waiting(), 0);
    }

    #[test]
    fn drop_oldest_keeps_the_queue_bounded() {
        let q = InputQueue::new(Overload::DropOldest, 3, 2, 10);
        for i in 0..10 {
            q.push(skel(i));
            q.push(objs(i));
        }
        let st = q.stats();
        assert_eq!(st.frames_skipped_backpressure, 7);
        assert_eq!(st.objects_skipped_backpressure, 8);
        assert_eq!(st.max_frames_waiting, 3);
        let got = q.pop_all(Duration::ZERO).unwrap();
        assert_eq!(
            stamps(&got),
            vec![('s', 7), ('s', 8), ('o', 8), ('s', 9), ('o', 9)]
        );
    }

    #[test]
    fn pop_times_out_empty_and_ends_after_close() {
        let q = InputQueue::new(Overload::SkipHops, 3, 3, 1);
        assert_eq!(q.pop_all(Duration::from_millis(5)).unwrap().len(), 0);
        q.push(skel(1));
        q.close();
        assert!(!q.push(skel(2)));
        assert_eq!(q.pop_all(Duration::ZERO).unwrap().len(), 1);
        assert!(q.pop_all(Duration::ZERO).is_none());
    }

    #[test]
    fn a_waiting_consumer_wakes_on_push() {
        let q = std::sync::Arc::new(InputQueue::new(Overload::SkipHops, 3, 3, 1));
        let q2 = q.clone();
        let h = std::thread::spawn(move || q2.pop_all(Duration::from_secs(10)));
        std::thread::sleep(Duration::from_millis(20));
        q.push(skel(1));
        let got = h.join().unwrap().unwrap();
        assert_eq!(got.len(), 1);
    }
}
