//! The service's request normalisation (`service::api::normalise_request`): any body gets a
//! job or a 4xx with a detail, never a panic.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let config = hairbake::service::Config::new(std::path::PathBuf::from("/nonexistent"));
    match hairbake::service::api::normalise_request(data, &config) {
        Ok(job) => assert!(job.rays >= 1),
        Err((status, detail)) => assert!(status.is_client_error() && !detail.is_empty(), "{status} {detail}"),
    }
});
