//! The tape: records operations in execution order and runs their backward passes in reverse.
