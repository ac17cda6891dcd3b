//! Parallel replay: the model's windows computed ahead in worker threads, the decisions made
//! in order.
//!
//! Everything a replay decides after the model (fusion, novelty, smoothing, the online
//! clusterer whose state carries from bag to bag) depends on the bags' order, but the windows
//! the model sees depend only on each bag's own messages. So each worker replays whole bags
//! through a session of its own, with a copy of the weights (the fast engine's: its own
//! workspace, the cores shared out among the workers), and hands every window's input and
//! output, in order, to a bounded channel for that bag. The main thread replays the bags in order through the one session of the run,
//! exactly as the sequential replay does, except that its model ([`Served`]) takes each
//! window's output from that channel when the window's input is the same, bit for bit, and
//! computes it itself otherwise. The results are therefore those of the sequential replay;
//! only the model's work is spread over the cores.
//!
//! A worker's decisions are thrown away: that duplicates the cheap part of the replay (bag
//! decoding, assembly, decisions), not the model. Workers take bags at most `2 × jobs` ahead
//! of the one the main thread is on, so memory is bounded by `2 × jobs × AHEAD` windows; a
//! bag longer than `AHEAD` windows keeps its worker at most that far ahead. If the workers
//! are gone (a panic), the main thread computes what is left itself.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Condvar, Mutex};

use crate::error::{Error, Result};
use crate::runtime::Runtime;
use crate::stream::{WindowModel, WindowOutput};

use super::{replay_bag, replay_in_order, replay_session_on, ReplayOptions};

/// Windows a worker may compute ahead of the main thread, per bag.
pub const AHEAD: usize = 256;

/// One window as a worker's pipeline asked for it, and the model's answer.
struct Computed {
    t: usize,
    coords: Vec<f32>,
    out: WindowOutput,
}

/// A worker's model: computes, and sends each window with its output to the bag's channel.
struct Sending {
    inner: Box<dyn WindowModel + Send>,
    tx: Option<SyncSender<Computed>>,
}

impl WindowModel for Sending {
    fn infer(&mut self, coords: &[f32], t: usize) -> Result<WindowOutput> {
        // Once the main thread has stopped listening, the rest of the bag is not computed.
        let Some(tx) = &self.tx else {
            return Err(Error::Other("parallel replay stopped".into()));
        };
        let out = self.inner.infer(coords, t)?;
        let sent = tx.send(Computed {
            t,
            coords: coords.to_vec(),
            out: out.clone(),
        });
        if sent.is_err() {
            self.tx = None;
        }
        Ok(out)
    }

    fn num_classes(&self) -> usize {
        self.inner.num_classes()
    }

    fn feat_dim(&self) -> usize {
        self.inner.feat_dim()
    }
}

/// The receiving end of the current bag's channel, set by the main loop before each bag.
type Slot = Arc<Mutex<Option<Receiver<Computed>>>>;

/// The main thread's model: the worker's output for a window whose input matches, else its
/// own computation (counted; after one mismatch the bag's channel is no longer read).
pub(super) struct Served {
    inner: Box<dyn WindowModel + Send>,
    slot: Slot,
    counts: Arc<ServedCounts>,
}

/// How the main thread's windows were served.
#[derive(Debug, Default)]
pub(super) struct ServedCounts {
    /// Windows taken from a worker.
    pub taken: AtomicUsize,
    /// Windows computed by the main thread (a worker had none, or another input).
    pub computed: AtomicUsize,
}

impl WindowModel for Served {
    fn infer(&mut self, coords: &[f32], t: usize) -> Result<WindowOutput> {
        let mut slot = self.slot.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(rx) = slot.as_ref() {
            match rx.recv() {
                Ok(c) if c.t == t && same_bits(&c.coords, coords) => {
                    self.counts.taken.fetch_add(1, Ordering::Relaxed);
                    return Ok(c.out);
                }
                Ok(_) => {
                    tracing::warn!(
                        "a worker of the parallel replay saw other windows than the replay; \
                         computing the rest of this bag here"
                    );
                    *slot = None;
                }
                // The worker is done with the bag (or failed): compute what is left.
                Err(_) => *slot = None,
            }
        }
        drop(slot);
        self.counts.computed.fetch_add(1, Ordering::Relaxed);
        self.inner.infer(coords, t)
    }

    fn num_classes(&self) -> usize {
        self.inner.num_classes()
    }

    fn feat_dim(&self) -> usize {
        self.inner.feat_dim()
    }
}

/// Whether two inputs are the same bit for bit (`==` on floats would match −0 with 0).
fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Who replays which bag: the bags handed out, their channels not yet read, and where the
/// main thread is.
struct Board {
    state: Mutex<BoardState>,
    changed: Condvar,
    bags: usize,
    /// Bags a worker may take ahead of the one the main thread is on.
    lead: usize,
}

struct BoardState {
    /// Receivers of the bags handed out and not yet taken by the main thread.
    ready: HashMap<usize, Receiver<Computed>>,
    /// The next bag to hand out.
    next: usize,
    /// The bag the main thread is on.
    reading: usize,
    /// Workers still running.
    alive: usize,
    /// The main loop has ended: nothing more is handed out or kept.
    closed: bool,
}

impl Board {
    fn new(bags: usize, workers: usize) -> Self {
        Board {
            state: Mutex::new(BoardState {
                ready: HashMap::new(),
                next: 0,
                reading: 0,
                alive: workers,
                closed: false,
            }),
            changed: Condvar::new(),
            bags,
            lead: 2 * workers.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BoardState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A worker's next bag and the sender of its channel, once it is within the lead of the
    /// main thread; `None` when the bags are all handed out or the main loop has ended.
    fn claim(&self) -> Option<(usize, SyncSender<Computed>)> {
        let mut st = self.lock();
        loop {
            if st.closed || st.next >= self.bags {
                return None;
            }
            if st.next < st.reading + self.lead {
                let i = st.next;
                st.next += 1;
                let (tx, rx) = sync_channel(AHEAD);
                st.ready.insert(i, rx);
                self.changed.notify_all();
                return Some((i, tx));
            }
            st = self.changed.wait(st).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// The channel of bag `i`, for the main thread; `None` when no worker is left to replay
    /// it.
    fn take(&self, i: usize) -> Option<Receiver<Computed>> {
        let mut st = self.lock();
        st.reading = i;
        self.changed.notify_all();
        loop {
            if let Some(rx) = st.ready.remove(&i) {
                return Some(rx);
            }
            if st.alive == 0 || st.closed {
                return None;
            }
            st = self.changed.wait(st).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// Ends the handing out and drops every channel not read, so that no sender waits.
    fn close(&self) {
        let mut st = self.lock();
        st.closed = true;
        st.ready.clear();
        self.changed.notify_all();
    }
}

/// Ends the handing out when the in-order loop ends, however it ends (an error, a panic).
struct Release<'a> {
    board: &'a Board,
    slot: &'a Slot,
}

impl Drop for Release<'_> {
    fn drop(&mut self) {
        *self.slot.lock().unwrap_or_else(|e| e.into_inner()) = None;
        self.board.close();
    }
}

/// Counts a worker out when it ends, however it ends, so that the main thread does not wait
/// for a bag nobody will replay.
struct Alive<'a>(&'a Board);

impl Drop for Alive<'_> {
    fn drop(&mut self) {
        let mut st = self.0.lock();
        st.alive = st.alive.saturating_sub(1);
        self.0.changed.notify_all();
    }
}

/// One worker: replays the bags the board hands it, each through a session of its own, until
/// none is left or the main loop has ended.
fn work(rt: &Runtime, board: &Board, bags: &[PathBuf], threads: usize) {
    let _alive = Alive(board);
    // Its messages (damage, labels, rejects) would repeat the in-order replay's of the same
    // bag: a worker logs nothing.
    tracing::subscriber::with_default(tracing::subscriber::NoSubscriber::default(), || {
        let models = rt.worker_models(threads);
        // It only computes: it writes no bags and keeps nothing.
        let quiet = ReplayOptions::default();
        while let Some((i, tx)) = board.claim() {
            let Some(bag) = bags.get(i) else { break };
            let model = Sending {
                inner: models.model(),
                tx: Some(tx),
            };
            // An error leaves the bag's channel short: the in-order replay computes the rest
            // itself, and meets the error, and reports it, itself.
            let _ = replay_session_on(rt, Box::new(model))
                .and_then(|mut ws| replay_bag(rt, &mut ws, bag, &quiet));
        }
    })
}

/// [`super::replay_each`] with `jobs` workers computing the model ahead (see the module docs).
pub(super) fn replay_each_parallel(
    rt: &Runtime,
    bags: &[PathBuf],
    opts: &ReplayOptions,
    jobs: usize,
    each: &mut dyn FnMut(super::SequenceResult) -> Result<()>,
) -> Result<()> {
    let slot: Slot = Arc::new(Mutex::new(None));
    let counts = Arc::new(ServedCounts::default());
    let served = Served {
        inner: rt.window_model(),
        slot: slot.clone(),
        counts: counts.clone(),
    };
    let mut session = replay_session_on(rt, Box::new(served))?;
    let board = Board::new(bags.len(), jobs);
    // The cores shared out among the workers (all of them, when there are fewer bags).
    let cores = super::jobs_or_cores(0);
    let threads = (cores / jobs).max(1);
    let result = std::thread::scope(|s| {
        // Before any worker runs: however the loop below ends, the handing out ends too and
        // no worker is left waiting on a channel that nobody reads.
        let _release = Release {
            board: &board,
            slot: &slot,
        };
        for _ in 0..jobs {
            s.spawn(|| work(rt, &board, bags, threads));
        }
        // Bag i's channel while it is replayed (none when the workers are gone: the model
        // runs here); afterwards whatever the worker still holds is not needed.
        let mut serve = |bag: Option<usize>| {
            *slot.lock().unwrap_or_else(|e| e.into_inner()) = bag.and_then(|i| board.take(i));
        };
        replay_in_order(rt, &mut session, bags, opts, each, &mut serve)
    });
    tracing::debug!(
        jobs,
        taken = counts.taken.load(Ordering::Relaxed),
        computed = counts.computed.load(Ordering::Relaxed),
        "parallel replay: windows from the workers / computed in order"
    );
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model whose every output is its call count, so that who computed a window shows.
    struct Counting {
        calls: usize,
    }

    impl WindowModel for Counting {
        fn infer(&mut self, _coords: &[f32], t: usize) -> Result<WindowOutput> {
            self.calls += 1;
            Ok(WindowOutput {
                logits: vec![self.calls as f32; 2 * t],
                feat: vec![0.0; t],
            })
        }
        fn num_classes(&self) -> usize {
            2
        }
        fn feat_dim(&self) -> usize {
            1
        }
    }

    /// Bags are handed out at most the lead ahead of the main thread; once no worker is left,
    /// the main thread is told so instead of waiting; after the close nothing is handed out.
    #[test]
    fn the_board_keeps_the_workers_within_the_lead_and_frees_the_main_thread() {
        let board = Board::new(10, 1);
        assert_eq!(board.lead, 2);
        let (a, _ta) = board.claim().unwrap();
        let (b, _tb) = board.claim().unwrap();
        assert_eq!((a, b), (0, 1));
        std::thread::scope(|s| {
            let third = s.spawn(|| board.claim().map(|c| c.0));
            std::thread::sleep(std::time::Duration::from_millis(50));
            assert!(!third.is_finished(), "a bag was handed out beyond the lead");
            assert!(board.take(0).is_some());
            assert!(board.take(1).is_some());
            assert_eq!(third.join().unwrap(), Some(2));
        });
        drop(Alive(&board));
        assert!(board.take(2).is_some(), "a bag handed out stays readable");
        assert!(
            board.take(3).is_none(),
            "waited for a bag nobody will replay"
        );
        board.close();
        assert!(board.claim().is_none());
    }

    /// Inputs differ when their bits do, as −0 and 0 do.
    #[test]
    fn inputs_are_compared_bit_for_bit() {
        assert!(same_bits(&[0.0, 1.5], &[0.0, 1.5]));
        assert!(!same_bits(&[0.0], &[-0.0]));
        assert!(!same_bits(&[0.0], &[0.0, 0.0]));
    }

    fn computed(coords: &[f32], t: usize, mark: f32) -> Computed {
        Computed {
            t,
            coords: coords.to_vec(),
            out: WindowOutput {
                logits: vec![mark; 2 * t],
                feat: vec![0.0; t],
            },
        }
    }

    /// Served takes a worker's window only when its input is the same; after a mismatch it
    /// computes the rest of the bag itself, and when the worker is done, too.
    #[test]
    fn served_windows_are_the_workers_only_for_the_same_input() {
        let (tx, rx) = sync_channel(8);
        let a = [1.0f32, 2.0, 3.0, 4.0];
        let b = [1.0f32, 2.0, 3.0, 5.0];
        tx.send(computed(&a, 4, -1.0)).unwrap();
        tx.send(computed(&a, 4, -2.0)).unwrap();
        // A window of another input, then one that would match again.
        tx.send(computed(&b, 4, -3.0)).unwrap();
        tx.send(computed(&a, 4, -4.0)).unwrap();
        let counts = Arc::new(ServedCounts::default());
        let slot: Slot = Arc::new(Mutex::new(Some(rx)));
        let mut m = Served {
            inner: Box::new(Counting { calls: 0 }),
            slot: slot.clone(),
            counts: counts.clone(),
        };
        assert_eq!(m.infer(&a, 4).unwrap().logits[0], -1.0);
        // Same input, other length: not the same window.
        assert_eq!(m.infer(&a, 2).unwrap().logits[0], 1.0);
        assert!(slot.lock().unwrap().is_none());
        assert_eq!(m.infer(&a, 4).unwrap().logits[0], 2.0);
        assert_eq!(counts.taken.load(Ordering::Relaxed), 1);
        assert_eq!(counts.computed.load(Ordering::Relaxed), 2);

        // A worker that finished early: what it did not send is computed.
        let (tx, rx) = sync_channel(8);
        tx.send(computed(&a, 4, -5.0)).unwrap();
        drop(tx);
        *slot.lock().unwrap() = Some(rx);
        assert_eq!(m.infer(&a, 4).unwrap().logits[0], -5.0);
        assert_eq!(m.infer(&b, 4).unwrap().logits[0], 3.0);
        assert_eq!(counts.taken.load(Ordering::Relaxed), 2);
    }
}
