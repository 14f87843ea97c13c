fn main() {
    // Only the `tch` backend loads libtorch; a robot build without it needs no rpath.
    #[cfg(feature = "tch")]
    pedreg_torch_link::emit();
}
