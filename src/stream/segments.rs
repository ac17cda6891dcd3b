//! Closed action segments from the stream of decided frames (published on `/owas/segments`).

use crate::msg::{ActionSegment, FrameAction, Header, Time};

struct Open {
    start: Time,
    end: Time,
    label_id: i32,
    label_name: String,
    novel: bool,
    pseudo_class: i32,
    num_frames: u32,
    novelty_sum: f64,
}

impl Open {
    fn new(a: &FrameAction) -> Self {
        Open {
            start: a.stamp,
            end: a.stamp,
            label_id: a.label_id,
            label_name: a.label_name.clone(),
            novel: a.novel,
            pseudo_class: a.pseudo_class,
            num_frames: 1,
            novelty_sum: a.novelty_score as f64,
        }
    }

    fn close(self, frame_id: &str) -> ActionSegment {
        ActionSegment {
            header: Header {
                stamp: self.end,
                frame_id: frame_id.to_string(),
            },
            start: self.start,
            end: self.end,
            label_id: self.label_id,
            label_name: self.label_name,
            novel: self.novel,
            pseudo_class: self.pseudo_class,
            num_frames: self.num_frames,
            mean_novelty_score: (self.novelty_sum / self.num_frames as f64) as f32,
        }
    }
}

/// Turns decided frames, in order, into closed segments: a segment is a run of frames with the
/// same label id (and novelty flag) and closes at the first frame with another label.
///
/// `start` and `end` are the stamps of the run's first and last frame (both inclusive); the
/// header stamp is `end`. [`SegmentBuilder::finish`] closes the last, still open segment.
pub struct SegmentBuilder {
    frame_id: String,
    open: Option<Open>,
}

impl SegmentBuilder {
    /// A builder whose segments carry `frame_id` in their header.
    pub fn new(frame_id: impl Into<String>) -> Self {
        SegmentBuilder {
            frame_id: frame_id.into(),
            open: None,
        }
    }

    /// Adds the next frame; returns the segment it closed, if any.
    pub fn push(&mut self, a: &FrameAction) -> Option<ActionSegment> {
        match &mut self.open {
            Some(o) if o.label_id == a.label_id && o.novel == a.novel => {
                o.end = a.stamp;
                o.num_frames += 1;
                o.novelty_sum += a.novelty_score as f64;
                None
            }
            _ => {
                let closed = self.open.take().map(|o| o.close(&self.frame_id));
                self.open = Some(Open::new(a));
                closed
            }
        }
    }

    /// Closes the open segment (end of stream).
    pub fn finish(&mut self) -> Option<ActionSegment> {
        self.open.take().map(|o| o.close(&self.frame_id))
    }

    /// Frames in the open segment so far.
    pub fn open_frames(&self) -> u32 {
        self.open.as_ref().map_or(0, |o| o.num_frames)
    }
}

/// All segments of a finished sequence of decided frames.
pub fn segments_of(frame_id: &str, frames: &[FrameAction]) -> Vec<ActionSegment> {
    let mut b = SegmentBuilder::new(frame_id);
    let mut out: Vec<ActionSegment> = frames.iter().filter_map(|a| b.push(a)).collect();
    out.extend(b.finish());
    out
}
