fn main() {
    pedreg_torch_link::emit();
}
