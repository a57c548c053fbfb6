//! What every room's error types share: the boxed library error kept as a `#[source]`.

/// An error from a library underneath a part (adb_client, candle, a parser), kept as the
/// source of the part's own error so the chain stays reachable through `Error::source`.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;
