"""One set of numba flags for every kernel of the project."""
from llvmlite import ir
import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

# cache: compile once per machine; error_model numpy: no zero-division branches in hot loops.
# fastmath without reassociation: x/L becomes x*(1/L) hoisted out of loops (arcp) and
# multiply-adds fuse (contract); sums keep their order, so results stay reproducible.
JIT = dict(cache=True, nogil=True, error_model="numpy",
           fastmath={"nnan", "ninf", "nsz", "arcp", "contract"})


def kernel(fn):
    return njit(**JIT)(fn)


def inline(fn):
    """Small scalar laws, inlined into the loops that call them."""
    return njit(inline="always", **JIT)(fn)


@inline
def as_index(i):
    """i (>= 0) as an unsigned index. numba makes every read at a signed index test it
    for a negative value (Python's wrap-around), a test and a select per array and read,
    which filled the hot loops: the list build's candidate loop was 1.35x as long, the
    packing's sweep 1.13x (measured). Mixed with a signed integer an unsigned one
    becomes a float: compare it with as_index(n), not n."""
    return np.uint64(i)


# Machine instructions numba does not expose, as LLVM intrinsics inlined into the
# kernels that call them: a population count (one instruction on x86-64 and ARM, where
# the bit-twiddling version took a dozen), a count of trailing zeros (the lowest set
# bit's place, one instruction: a scan over the set bits of a word costs a step per
# set bit, not per bit), a prefetch (a hint: it cannot fault or
# change a result, and it starts a read that would otherwise miss when it is needed),
# and the claim of a 64-byte line of bits as vector operations.

@intrinsic
def popcount(typingctx, word):
    """Number of set bits of a uint64."""
    if word != types.uint64:
        return None

    def codegen(context, builder, signature, args):
        return builder.zext(builder.ctpop(args[0]), ir.IntType(64))
    return types.int64(types.uint64), codegen


@intrinsic
def trailing_zeros(typingctx, word):
    """The place of the lowest set bit of a uint64 (undefined for 0: the callers ask only
    of a word with a bit set)."""
    if word != types.uint64:
        return None

    def codegen(context, builder, signature, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 1))
    return types.uint64(types.uint64), codegen


def _prefetch_codegen(context, builder, signature, args):
    """llvm.prefetch (read, keep in all levels, data) of the element the index
    arguments name, the array's remaining axes at 0."""
    array_type = signature.args[0]
    view = context.make_array(array_type)(context, builder, args[0])
    index = [context.cast(builder, value, kind, types.intp) for value, kind in zip(args[1:], signature.args[1:])]
    index += [context.get_constant(types.intp, 0)] * (array_type.ndim - len(index))
    pointer = cgutils.get_item_pointer(context, builder, array_type, view, index, wraparound=False)
    byte_pointer = ir.PointerType(ir.IntType(8))
    function = cgutils.get_or_insert_function(
        builder.module, ir.FunctionType(ir.VoidType(), [byte_pointer] + [ir.IntType(32)] * 3), "llvm.prefetch")
    read, keep, data = (ir.Constant(ir.IntType(32), v) for v in (0, 3, 1))
    builder.call(function, [builder.bitcast(pointer, byte_pointer), read, keep, data])
    return context.get_dummy_value()


@intrinsic
def prefetch_item(typingctx, array, i):
    """Start reading the cache line of array[i] (of its row i, at its start)."""
    if not (isinstance(array, types.Array) and isinstance(i, types.Integer)):
        return None
    return types.void(array, i), _prefetch_codegen


LINE_WORDS = 8      # 64-bit words in a 64-byte cache line


@intrinsic
def claim_bits(typingctx, lines, row, free_bits):
    """hit = lines[row, :8] & free_bits[:8]; free_bits[:8] ^= hit; returns the number of
    bits in hit. One cache line of bits (lines: 2-D C-contiguous uint64 with at least
    LINE_WORDS columns; free_bits: contiguous uint64 with at least LINE_WORDS words;
    the caller guarantees both) as <8 x i64> operations: an AND, a vector popcount and
    its sum, an XOR (AVX-512: five instructions where the words one by one took ~35,
    and the free words stay out of the scalar registers a long loop runs short of;
    elsewhere LLVM splits them into what the target has: the same result)."""
    if not (isinstance(lines, types.Array) and lines.ndim == 2 and lines.layout == "C"
            and lines.dtype == types.uint64 and isinstance(row, types.Integer)
            and isinstance(free_bits, types.Array) and free_bits.dtype == types.uint64
            and free_bits.layout in "CA"):
        return None

    def codegen(context, builder, signature, args):
        lines_type, row_type, free_type = signature.args
        lines_view = context.make_array(lines_type)(context, builder, args[0])
        free_view = context.make_array(free_type)(context, builder, args[2])
        index = [context.cast(builder, args[1], row_type, types.intp), context.get_constant(types.intp, 0)]
        line_pointer = cgutils.get_item_pointer(context, builder, lines_type, lines_view, index, wraparound=False)
        vector = ir.VectorType(ir.IntType(64), LINE_WORDS)
        pointer = ir.PointerType(vector)
        free_pointer = builder.bitcast(free_view.data, pointer)
        line = builder.load(builder.bitcast(line_pointer, pointer), align=8)
        free = builder.load(free_pointer, align=8)
        hit = builder.and_(line, free)
        builder.store(builder.xor(free, hit), free_pointer, align=8)
        count = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vector, [vector]), "llvm.ctpop.v8i64")
        total = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(64), [vector]),
                                               "llvm.vector.reduce.add.v8i64")
        return builder.call(total, [builder.call(count, [hit])])
    return types.int64(lines, row, free_bits), codegen
