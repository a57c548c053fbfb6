//! Integration tests of `sega-actors`.

mod sim;
