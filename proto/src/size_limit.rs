//! RESOURCE_EXHAUSTED for a request over a server's size limit, as gRPC's status-code table
//! gives it ("Some resource has been exhausted … a server out of memory or disk space … a
//! message larger than the limit").
//!
//! tonic 0.14 refuses a message whose length prefix passes `max_decoding_message_size` with
//! OUT_OF_RANGE ("Error, decoded message length too large: found N bytes, the limit is: M
//! bytes"), before it reads the body. [`SizeStatusLayer`] sits between the transport and the
//! services and rewrites exactly that status, in the trailers-only response tonic sends for a
//! request it could not decode (grpc-status in the headers), into RESOURCE_EXHAUSTED with the
//! same figures. Every other status passes untouched, OUT_OF_RANGE from a handler included.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use tonic::{Code, Status};

/// The start of tonic's message for a request over the decoding limit.
pub const TONIC_TOO_LARGE: &str = "Error, decoded message length too large";

/// Rewrite an OUT_OF_RANGE "decoded message length too large" status in `headers` into
/// RESOURCE_EXHAUSTED. Returns whether it did.
pub fn rewrite_size_status(headers: &mut http::HeaderMap) -> bool {
    let Some(status) = Status::from_header_map(headers) else { return false };
    if status.code() != Code::OutOfRange || !status.message().starts_with(TONIC_TOO_LARGE) {
        return false;
    }
    let figures = status.message().trim_start_matches(TONIC_TOO_LARGE).trim_start_matches(':').trim();
    let rewritten = Status::resource_exhausted(format!("request message too large: {figures}"));
    rewritten.add_header(headers).is_ok()
}

/// The tower layer of [`rewrite_size_status`], for `tonic::transport::Server::layer`.
#[derive(Clone, Copy, Debug, Default)]
pub struct SizeStatusLayer;

impl<S> tower::Layer<S> for SizeStatusLayer {
    type Service = SizeStatus<S>;
    fn layer(&self, inner: S) -> Self::Service {
        SizeStatus { inner }
    }
}

/// The service of [`SizeStatusLayer`].
#[derive(Clone, Debug)]
pub struct SizeStatus<S> {
    inner: S,
}

impl<S, B, RB> tower::Service<http::Request<B>> for SizeStatus<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<S::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let fut = self.inner.call(req);
        Box::pin(async move {
            let mut res = fut.await?;
            rewrite_size_status(res.headers_mut());
            Ok(res)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(status: Status) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        status.add_header(&mut h).unwrap();
        h
    }

    #[test]
    fn tonics_oversize_status_becomes_resource_exhausted_with_its_figures() {
        let mut h = headers(Status::out_of_range(
            "Error, decoded message length too large: found 9000000 bytes, the limit is: 8388608 bytes",
        ));
        assert!(rewrite_size_status(&mut h));
        let s = Status::from_header_map(&h).unwrap();
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert_eq!(s.message(), "request message too large: found 9000000 bytes, the limit is: 8388608 bytes");
    }

    #[test]
    fn every_other_status_passes_untouched() {
        for status in [
            Status::out_of_range("version 9 is out of range"),
            Status::invalid_argument("Error, decoded message length too large"),
            Status::ok(""),
        ] {
            let mut h = headers(status.clone());
            assert!(!rewrite_size_status(&mut h), "{status:?}");
            let s = Status::from_header_map(&h).unwrap();
            assert_eq!((s.code(), s.message()), (status.code(), status.message()));
        }
        assert!(!rewrite_size_status(&mut http::HeaderMap::new()));
    }
}
