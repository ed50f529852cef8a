//! Client-side tests of the inference API: one binary, one `spawn_app()` per test.

mod auth;
mod bad_input;
mod data;
mod grpc;
mod helpers;
mod localize;
mod manage;
mod openapi;
