//! Logging: tracing to stderr, and owas's own events also to `/rosout` while the node runs.

use std::io::IsTerminal;

use tracing::field::{Field, Visit};
use tracing_subscriber::layer::{Context, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

/// owas at info, its dependencies at warn. rustdds warns about every datagram over 1500
/// bytes (UDP fragments them, which is normal), and ros2-client echoes each `/rosout` message
/// back into tracing, which would print every owas line twice.
pub const DEFAULT_FILTER: &str =
    "owas=info,warn,rustdds::network::udp_sender=error,ros2_client::rosout=off";

/// Installs the subscriber: `OWAS_LOG` (an `EnvFilter` directive) or [`DEFAULT_FILTER`];
/// colour only when stderr is a terminal.
pub fn init() {
    let filter =
        EnvFilter::try_from_env("OWAS_LOG").unwrap_or_else(|_| EnvFilter::new(DEFAULT_FILTER));
    tracing_subscriber::registry()
        .with(filter)
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_ansi(std::io::stderr().is_terminal()),
        )
        .with(Rosout)
        .with(QuietUnmatched)
        .init();
}

/// ros2-client logs an ERROR ("get_subscription_count: Publisher … not known to node") each
/// time a publisher's or subscription's match count is asked before its first match. The
/// count is 0 then, which is the answer: a peer polling for its first match (the bag
/// publisher, the benchmarks, the soak) printed hundreds of these in normal operation.
struct QuietUnmatched;

impl<S: tracing::Subscriber> Layer<S> for QuietUnmatched {
    fn event_enabled(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) -> bool {
        if *event.metadata().level() != tracing::Level::ERROR {
            return true;
        }
        // ros2-client logs through `log`: the record's target travels as a field.
        let mut text = Text::default();
        event.record(&mut text);
        let from_node = event.metadata().target() == "ros2_client::node"
            || text.0.contains("log.target=\"ros2_client::node\"")
            || text.0.contains("log.target=ros2_client::node");
        !(from_node && text.0.contains("not known to node"))
    }
}

/// Hands owas's events at info and above to [`owas::ros::rosout`].
struct Rosout;

impl<S: tracing::Subscriber> Layer<S> for Rosout {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        if *meta.level() > tracing::Level::INFO || !meta.target().starts_with("owas") {
            return;
        }
        let mut text = Text::default();
        event.record(&mut text);
        owas::ros::rosout::publish(
            *meta.level(),
            &text.0,
            meta.file().unwrap_or_default(),
            meta.target(),
            meta.line().unwrap_or(0),
        );
    }
}

/// The message, then the other fields as `key=value`, as the terminal shows them.
#[derive(Default)]
struct Text(String);

impl Visit for Text {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0.insert_str(0, &format!("{value:?}"));
        } else {
            self.0.push_str(&format!(" {}={value:?}", field.name()));
        }
    }

    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.insert_str(0, value);
        } else {
            self.0.push_str(&format!(" {}={value}", field.name()));
        }
    }
}
