//! strider runtime (placeholder root; filled by the runtime issue).
#![no_std]
