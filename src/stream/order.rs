//! The order in which input messages reach the stream: their log time.
//!
//! The node sees messages in the order they arrive, and a bag records that order as each
//! message's log time (`ros2 bag record` stamps a message when it receives it; `ros2 bag play`
//! publishes in log-time order). So every driver feeds [`super::Session`] in log-time order:
//! - the replay passes each bag message's log time; a bag's file order may differ from it
//!   (chunks may overlap in time), which [`LogOrder`] restores within a bounded window;
//! - the node orders each round of samples it takes off DDS by their source timestamps (the
//!   publishers' send times) through a [`LogOrder`], and feeds them in that order, so a bag
//!   played into the node arrives in the bag's log-time order however the samples were
//!   batched on the way;
//! - a [`crate::take::Take`] has no log times: [`take_arrivals`] gives it the ones
//!   `bag::write_take` writes, so training, evaluation of a take and the replay of its bag
//!   see one order.
//!
//! Header stamps are not an order: a late objects message has an early stamp. The frame
//! assembler pairs by stamp whatever the arrival order within its wait bound.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

pub use crate::take::{take_arrivals, TakeMessage};

/// A bounded reorder buffer that releases items in log-time order (ties in push order).
///
/// The buffer holds `window` items; when it is full, the earliest is released. An item
/// earlier than one already released is therefore released at once and counted as late
/// ([`LogOrder::late`]). A window of 0 or 1 releases every item as it comes (the node's
/// case: arrival order is log-time order).
#[derive(Debug)]
pub struct LogOrder<T> {
    window: usize,
    heap: BinaryHeap<Reverse<(u64, u64, usize)>>,
    slots: Vec<Option<T>>,
    free: Vec<usize>,
    seq: u64,
    last_out: Option<u64>,
    late: u64,
}

impl<T> LogOrder<T> {
    /// A buffer of `window` items.
    pub fn new(window: usize) -> Self {
        LogOrder {
            window,
            heap: BinaryHeap::new(),
            slots: Vec::new(),
            free: Vec::new(),
            seq: 0,
            last_out: None,
            late: 0,
        }
    }

    /// Items fed later than an item with a later log time had been released.
    pub fn late(&self) -> u64 {
        self.late
    }

    /// Items held back now.
    pub fn len(&self) -> usize {
        self.heap.len()
    }

    /// Whether nothing is held back.
    pub fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }

    /// Adds an item; returns those now due, in order.
    pub fn push(&mut self, log_ns: u64, item: T) -> Vec<(u64, T)> {
        let slot = match self.free.pop() {
            Some(s) => {
                self.slots[s] = Some(item);
                s
            }
            None => {
                self.slots.push(Some(item));
                self.slots.len() - 1
            }
        };
        self.heap.push(Reverse((log_ns, self.seq, slot)));
        self.seq += 1;
        let mut out = Vec::new();
        while self.heap.len() >= self.window.max(1) {
            out.extend(self.pop());
        }
        out
    }

    /// Releases everything held back, in order (end of input).
    pub fn drain(&mut self) -> Vec<(u64, T)> {
        let mut out = Vec::with_capacity(self.heap.len());
        while let Some(x) = self.pop() {
            out.push(x);
        }
        out
    }

    /// Releases everything held back, in order, and starts afresh: the next item is not late
    /// whatever its log time (a new bag or stream may restart its clock). The late count
    /// stays.
    pub fn restart(&mut self) -> Vec<(u64, T)> {
        let out = self.drain();
        self.last_out = None;
        out
    }

    fn pop(&mut self) -> Option<(u64, T)> {
        let Reverse((t, _, slot)) = self.heap.pop()?;
        self.free.push(slot);
        if self.last_out.is_some_and(|l| t < l) {
            self.late += 1;
        }
        self.last_out = Some(self.last_out.map_or(t, |l| l.max(t)));
        self.slots[slot].take().map(|item| (t, item))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn releases_in_log_time_order_within_the_window() {
        let mut o = LogOrder::new(2);
        let mut out = Vec::new();
        for (t, x) in [(5, 'a'), (3, 'b'), (4, 'c'), (9, 'd'), (1, 'e')] {
            out.extend(o.push(t, x));
        }
        out.extend(o.drain());
        let items: Vec<char> = out.iter().map(|&(_, x)| x).collect();
        // 'e' (t = 1) comes after 3, 4 and 5 were released: late, released at once.
        assert_eq!(items, ['b', 'c', 'a', 'e', 'd']);
        assert_eq!(o.late(), 1);
    }

    #[test]
    fn window_zero_passes_items_through_and_ties_keep_push_order() {
        let mut o = LogOrder::new(0);
        assert_eq!(o.push(7, 1), vec![(7, 1)]);
        assert_eq!(o.push(7, 2), vec![(7, 2)]);
        assert_eq!(o.push(6, 3), vec![(6, 3)]);
        assert_eq!(o.late(), 1);
        assert!(o.is_empty());
    }

    #[test]
    fn a_restart_forgets_the_clock_but_keeps_the_count() {
        let mut o = LogOrder::new(0);
        o.push(50, 'a');
        o.push(40, 'b');
        assert_eq!(o.late(), 1);
        assert!(o.restart().is_empty());
        // A new stream whose clock starts earlier is not late.
        o.push(10, 'c');
        o.push(20, 'd');
        assert_eq!(o.late(), 1);
    }
}
